"""The tiny offline VLM and the chat template's per-turn loss masking (trainers.tiny, trainers.chat)."""

import torch
from PIL import Image

SYSTEM = [{"type": "text", "text": "You are a placement agent."}]


def _conversation():
    return [
        {"role": "system", "content": SYSTEM},
        {"role": "user", "content": [{"type": "text", "text": "turn 1"}, {"type": "image"}, {"type": "image"}]},
        {"role": "assistant", "content": [{"type": "text", "text": '<permute_axis>{"x":"-y","z":"x"}</permute_axis>'}],
         "train": False},
        {"role": "user", "content": [{"type": "text", "text": "turn 2"}, {"type": "image"}]},
        {"role": "assistant", "content": [{"type": "text", "text": "<stop>{}</stop>"}], "train": True},
    ]


def test_tiny_vlm_loads_through_auto_classes(tiny_vlm_dir):
    from transformers import AutoModelForImageTextToText, AutoProcessor

    import trainers.tiny  # noqa: F401  (registers the image-only processor class)

    model, info = AutoModelForImageTextToText.from_pretrained(tiny_vlm_dir, output_loading_info=True)
    # every saved tensor is used and none is left at a fresh random init
    assert not info["missing_keys"] and not info["unexpected_keys"] and not info["mismatched_keys"]
    processor = AutoProcessor.from_pretrained(tiny_vlm_dir)
    assert type(model).__name__ == "Qwen2_5_VLForConditionalGeneration"
    assert type(processor).__name__ == "ImageOnlyQwenVLProcessor"
    n_params = sum(p.numel() for p in model.parameters())
    assert 2e6 < n_params < 2e7
    tok = processor.tokenizer
    assert tok.convert_ids_to_tokens(model.config.image_token_id) == "<|image_pad|>"
    assert tok.eos_token == "<|im_end|>" and tok.pad_token_id != tok.eos_token_id

    text = processor.apply_chat_template(_conversation(), tokenize=False)
    images = [Image.new("RGB", (112, 112), c) for c in ("red", "green", "blue")]
    batch = processor(text=[text], images=images, return_tensors="pt")
    # 112 px, patch 14, merge 2 -> 16 LM tokens per image
    assert int((batch["input_ids"] == model.config.image_token_id).sum()) == 3 * 16
    with torch.no_grad():
        logits = model(**batch).logits
    assert logits.shape[-1] == len(tok) and torch.isfinite(logits).all()


def test_build_is_deterministic(tmp_path, tiny_vlm_dir):
    from safetensors.torch import load_file

    from trainers.tiny import build_tiny_vlm

    other = build_tiny_vlm(tmp_path / "again", seed=0)
    a, b = load_file(tiny_vlm_dir / "model.safetensors"), load_file(other / "model.safetensors")
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert (tiny_vlm_dir / "tokenizer.json").read_text() == (other / "tokenizer.json").read_text()


def test_injected_turns_get_no_loss(tiny_vlm_dir):
    from transformers import AutoProcessor

    import trainers.tiny  # noqa: F401

    tok = AutoProcessor.from_pretrained(tiny_vlm_dir).tokenizer
    out = tok.apply_chat_template(_conversation(), tokenize=True, return_dict=True, return_assistant_tokens_mask=True)
    ids, mask = out["input_ids"], out["assistant_masks"]
    supervised = tok.decode([i for i, m in zip(ids, mask) if m])
    assert supervised == "<stop>{}</stop><|im_end|>"  # the train=false permute_axis turn is context only
    assert "permute_axis" in tok.decode(ids)
    # without the flag both assistant turns are supervised
    conv = _conversation()
    for m in conv:
        m.pop("train", None)
    out = tok.apply_chat_template(conv, tokenize=True, return_dict=True, return_assistant_tokens_mask=True)
    supervised = tok.decode([i for i, m in zip(out["input_ids"], out["assistant_masks"]) if m])
    assert supervised.count("<|im_end|>") == 2 and "permute_axis" in supervised


def test_chat_template_matches_chatml_layout():
    from trainers.chat import CHAT_TEMPLATE
    from trainers.tiny import build_tokenizer

    tok = build_tokenizer()
    assert tok.chat_template == CHAT_TEMPLATE
    text = tok.apply_chat_template(_conversation()[:2], tokenize=False, add_generation_prompt=True)
    assert text == (
        "<|im_start|>system\nYou are a placement agent.<|im_end|>\n"
        "<|im_start|>user\nturn 1<|vision_start|><|image_pad|><|vision_end|>"
        "<|vision_start|><|image_pad|><|vision_end|><|im_end|>\n<|im_start|>assistant\n"
    )

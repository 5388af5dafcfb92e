"""A tiny random-init Qwen2.5-VL with a locally trained tokenizer, built offline, for tests and CPU demos.

``python -m trainers.tiny --out DIR`` (or :func:`build_tiny_vlm`) writes a directory that
``AutoModelForImageTextToText.from_pretrained(DIR)`` and ``AutoProcessor.from_pretrained(DIR)`` load, the
same way a hub checkpoint such as ``Qwen/Qwen2.5-VL-3B-Instruct`` loads. Nothing is downloaded:

- the model is ``Qwen2_5_VLForConditionalGeneration`` from a small config (text hidden 256, 4 layers,
  vision depth 4; ~5 M parameters) with random weights from a fixed seed;
- the tokenizer is a byte-level BPE trained here with ``tokenizers`` on action- and instruction-like text,
  with the Qwen special tokens, so the same chat template and image markers apply;
- the processor is :class:`ImageOnlyQwenVLProcessor`: Qwen2.5-VL's processor without the video processor,
  which cannot be built on a CPU machine without torchvision (see ``TRAINING_NOTES.md``). Importing
  this module registers it with ``AutoProcessor`` so that a saved directory loads by class name
  (``trainers.models.load_processor`` imports it for you).

The tokenizer's training corpus is the env's system prompt and instruction texts (``gizmo_gym.conversation``)
plus tag/JSON-shaped lines for vocabulary coverage — not a grammar: action texts are written and parsed only by
``gizmo_gym.actions``.
"""

from __future__ import annotations

import argparse
import json
import random
from pathlib import Path

from trainers.chat import CHAT_TEMPLATE, END_OF_TURN

SPECIAL_TOKENS = [
    "<|endoftext|>",
    "<|im_start|>",
    "<|im_end|>",
    "<|vision_start|>",
    "<|vision_end|>",
    "<|image_pad|>",
    "<|video_pad|>",
]
"""Qwen-VL special tokens; ids 0..6 in the tiny tokenizer, in this order."""

TEXT_CONFIG = {
    "hidden_size": 256,
    "intermediate_size": 768,
    "num_hidden_layers": 4,
    "num_attention_heads": 4,
    "num_key_value_heads": 2,
    "max_position_embeddings": 8192,
    "rope_parameters": {"rope_type": "default", "rope_theta": 10000.0, "mrope_section": [8, 12, 12]},
}
"""Text-tower size of the tiny model (head_dim 64; the mrope sections sum to head_dim / 2)."""

VISION_CONFIG = {
    "depth": 4,
    "hidden_size": 128,
    "intermediate_size": 256,
    "num_heads": 4,
    "patch_size": 14,
    "spatial_merge_size": 2,
    "temporal_patch_size": 2,
    "out_hidden_size": 256,
    "window_size": 112,
    "fullatt_block_indexes": [1, 3],
}
"""Vision-tower size of the tiny model; a 112x112 image becomes 16 LM tokens, 224x224 64."""

_CORPUS_WORDS = (
    "update_pose switch_obs permute_axis stop rotate translate scale order ZXY x y z -x -y -z "
    "You are a placement agent. Align the asset with the object in the images by operating the gizmo. "
    "The gizmo shows the asset's local axes: red x, green y, blue z. Reply with exactly one action tag. "
    "Task target object category box referring text turn turns left of main view orthographic view "
    "auxiliary view the last action was rejected because invalid unknown tag missing field out of bounds "
    "rotation translation size current pose degrees relative to size"
)


def _tokenizer_corpus(n_lines: int = 3000, seed: int = 0) -> list[str]:
    """Lines of tag/JSON-shaped text and instruction words for BPE training (vocabulary coverage only)."""
    from gizmo_gym.conversation import SYSTEM_PROMPT, instruction_text

    rng = random.Random(seed)
    tags = ["update_pose", "switch_obs", "permute_axis", "stop"]
    axes = ["x", "y", "z", "-x", "-y", "-z"]
    # the env's own texts, so that the tiny model's prompts are short (a few hundred tokens, not thousands)
    lines = [_CORPUS_WORDS] + [SYSTEM_PROMPT] * 50
    for t in range(12):
        lines.append(instruction_text(category="object", referring_text="the object on the table",
                                      box2d=(rng.randint(0, 200), rng.randint(0, 200), rng.randint(0, 320),
                                             rng.randint(0, 240)), turn=t, max_turns=12,
                                      captions=["main 0: input", "main 0: render", "ortho +x | right +y, up +z"],
                                      last_error="invalid JSON" if t % 3 == 0 else None))
    for _ in range(n_lines):
        tag = rng.choice(tags)
        fields = {}
        for key in ("rotate", "translate", "scale"):
            if rng.random() < 0.5:
                fields[key] = {a: round(rng.uniform(-40, 40) if key == "rotate" else rng.uniform(-1, 1), 2)
                               for a in ("z", "x", "y") if rng.random() < 0.7}
        body = {
            "update_pose": json.dumps(fields, separators=(",", ":")),
            "permute_axis": json.dumps({"x": rng.choice(axes), "z": rng.choice(axes)}, separators=(",", ":")),
            "switch_obs": "permute_axis",
            "stop": "{}",
        }[tag]
        lines.append(f"<{tag}>{body}</{tag}>")
        lines.append(" ".join(rng.sample(_CORPUS_WORDS.split(), 12)) + f" {rng.randint(0, 12)}")
    return lines


def build_tokenizer(vocab_size: int = 1024, seed: int = 0):
    """Train the tiny byte-level BPE tokenizer.

    Args:
        vocab_size: target vocabulary size including the special tokens.
        seed: corpus seed (the result is deterministic for a given seed).

    Returns:
        A ``transformers.PreTrainedTokenizerFast`` with the Qwen special tokens, ``<|endoftext|>`` as pad,
        ``<|im_end|>`` as EOS, left padding and :data:`~trainers.chat.CHAT_TEMPLATE`.
    """
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers import PreTrainedTokenizerFast

    bpe = Tokenizer(models.BPE())
    bpe.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    bpe.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=vocab_size,
        special_tokens=SPECIAL_TOKENS,
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        show_progress=False,
    )
    bpe.train_from_iterator(_tokenizer_corpus(seed=seed), trainer=trainer)
    tok = PreTrainedTokenizerFast(
        tokenizer_object=bpe,
        eos_token=END_OF_TURN,
        pad_token="<|endoftext|>",
        padding_side="left",
        extra_special_tokens={"image_token": "<|image_pad|>", "video_token": "<|video_pad|>",
                              "vision_bos_token": "<|vision_start|>", "vision_eos_token": "<|vision_end|>"},
    )
    tok.add_special_tokens({"additional_special_tokens": SPECIAL_TOKENS[1:]})
    tok.chat_template = CHAT_TEMPLATE
    return tok


def _processor_class():
    from transformers.models.qwen2_5_vl.processing_qwen2_5_vl import Qwen2_5_VLProcessor

    class ImageOnlyQwenVLProcessor(Qwen2_5_VLProcessor):
        """Qwen2.5-VL processor without a video processor (images and text only)."""

        def __init__(self, image_processor=None, tokenizer=None, chat_template=None, **kwargs):
            super().__init__(image_processor=image_processor, tokenizer=tokenizer, video_processor=None,
                             chat_template=chat_template, **kwargs)

    ImageOnlyQwenVLProcessor.__module__ = __name__
    return ImageOnlyQwenVLProcessor


_REGISTERED: dict = {}


def register_processor():
    """Register :class:`ImageOnlyQwenVLProcessor` with ``AutoProcessor`` (idempotent) and return it."""
    if "cls" not in _REGISTERED:
        from transformers import AutoProcessor

        cls = _processor_class()
        # A string key: the stock Qwen2.5-VL mapping stays untouched; lookup by class name finds ours.
        AutoProcessor.register("gizmo_image_only_qwen_vl", cls, exist_ok=True)
        _REGISTERED["cls"] = cls
    return _REGISTERED["cls"]


ImageOnlyQwenVLProcessor = register_processor()


def build_processor(tokenizer=None, image_size: int = 112):
    """The image-only Qwen2.5-VL processor around a tokenizer.

    Args:
        tokenizer: defaults to :func:`build_tokenizer`.
        image_size: images are resized so that ``image_size`` x ``image_size`` input keeps its size (pixel
            bounds are set to that area); 112 gives 16 LM tokens per image.

    Returns:
        An ``ImageOnlyQwenVLProcessor``.
    """
    from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

    cls = register_processor()
    tokenizer = tokenizer if tokenizer is not None else build_tokenizer()
    pixels = image_size * image_size
    image_processor = Qwen2VLImageProcessorPil(
        patch_size=VISION_CONFIG["patch_size"],
        merge_size=VISION_CONFIG["spatial_merge_size"],
        temporal_patch_size=VISION_CONFIG["temporal_patch_size"],
        size={"shortest_edge": pixels, "longest_edge": pixels},
    )
    return cls(image_processor=image_processor, tokenizer=tokenizer, chat_template=CHAT_TEMPLATE)


def build_model(tokenizer, seed: int = 0, context: int | None = None):
    """A random-init ``Qwen2_5_VLForConditionalGeneration`` sized by :data:`TEXT_CONFIG` / :data:`VISION_CONFIG`.

    Args:
        tokenizer: the tokenizer whose vocabulary and special-token ids the model uses.
        seed: torch seed for the initial weights.
        context: ``max_position_embeddings`` (``None``: :data:`TEXT_CONFIG`'s 8,192). It holds no parameters
            (the rotary frequencies do not depend on it), so the weights of a seed are the same for any value;
            the trainers' budget check reads it as the model's context length.
    """
    import torch
    from transformers import Qwen2_5_VLConfig, Qwen2_5_VLForConditionalGeneration

    ids = {t: tokenizer.convert_tokens_to_ids(t) for t in SPECIAL_TOKENS}
    text = dict(TEXT_CONFIG, vocab_size=len(tokenizer), bos_token_id=ids["<|endoftext|>"],
                **({"max_position_embeddings": int(context)} if context is not None else {}),
                eos_token_id=ids[END_OF_TURN], pad_token_id=ids["<|endoftext|>"])
    config = Qwen2_5_VLConfig(
        text_config=text,
        vision_config=dict(VISION_CONFIG),
        image_token_id=ids["<|image_pad|>"],
        video_token_id=ids["<|video_pad|>"],
        vision_start_token_id=ids["<|vision_start|>"],
        vision_end_token_id=ids["<|vision_end|>"],
        tie_word_embeddings=False,
    )
    torch.manual_seed(seed)
    model = Qwen2_5_VLForConditionalGeneration(config)
    model.generation_config.eos_token_id = ids[END_OF_TURN]
    model.generation_config.pad_token_id = ids["<|endoftext|>"]
    model.generation_config.bos_token_id = ids["<|endoftext|>"]
    return model


def build_tiny_vlm(out_dir: str | Path, seed: int = 0, image_size: int = 112, overwrite: bool = False,
                   context: int | None = None) -> Path:
    """Build the tiny VLM and its processor and ``save_pretrained`` both into ``out_dir``.

    Args:
        out_dir: destination directory (created).
        seed: seed of the weights and of the tokenizer corpus.
        image_size: the processor's image side in pixels (see :func:`build_processor`).
        overwrite: rebuild even when ``out_dir`` already holds a model; otherwise an existing build is reused.
        context: the model's context length (see :func:`build_model`; ``None``: 8,192).

    Returns:
        The directory, loadable with ``AutoModelForImageTextToText`` / ``AutoProcessor.from_pretrained``.
    """
    out = Path(out_dir)
    if not overwrite and (out / "config.json").is_file() and (out / "processor_config.json").is_file():
        register_processor()
        return out
    out.mkdir(parents=True, exist_ok=True)
    processor = build_processor(build_tokenizer(seed=seed), image_size=image_size)
    model = build_model(processor.tokenizer, seed=seed, context=context)
    model.save_pretrained(out)
    processor.save_pretrained(out)
    return out


def built_image_size(out_dir: str | Path) -> int:
    """The image side the processor saved in ``out_dir`` resizes to (its ``longest_edge`` pixel bound)."""
    import json

    cfg = json.loads((Path(out_dir) / "processor_config.json").read_text())
    size = cfg.get("image_processor", cfg).get("size", {})
    return int(round(size["longest_edge"] ** 0.5))


def main(argv: list[str] | None = None) -> None:
    """CLI: ``python -m trainers.tiny --out DIR [--seed S] [--image-size PX] [--context N] [--overwrite]``."""
    ap = argparse.ArgumentParser(prog="python -m trainers.tiny", description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--image-size", type=int, default=112)
    ap.add_argument("--context", type=int, default=None, help="max_position_embeddings (default 8192)")
    ap.add_argument("--overwrite", action="store_true")
    args = ap.parse_args(argv)
    out = build_tiny_vlm(args.out, seed=args.seed, image_size=args.image_size, overwrite=args.overwrite,
                         context=args.context)
    print(f"tiny VLM written to {out}")


if __name__ == "__main__":
    main()

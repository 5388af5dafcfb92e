"""Token-level generation: continue token sequences (with their images) by one assistant turn.

The core under :class:`trainers.policies.VLMPolicy` and the GRPO rollouts (:mod:`trainers.rollouts`):
:func:`generate_turns` returns the new token ids, the sampler's log-probs of them (what TIS needs) and the
decoded text; :func:`encode_text` turns rendered chat text into token ids with the image placeholders
expanded; :func:`image_inputs` preprocesses images once per image object. Nothing here parses actions:
validity is the env's call (``gizmo_gym.actions.parse_action``). Imports ``torch`` / ``transformers`` only
inside the functions.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from gizmo_gym.errors import GizmoError
from trainers.chat import END_OF_TURN

__all__ = ["Generation", "PolicyError", "encode_text", "generate_turns", "image_inputs"]


class PolicyError(GizmoError, ValueError):
    """A policy used with inputs it cannot act on (e.g. images that do not match the image parts)."""


@dataclass
class Generation:
    """One generated turn."""

    token_ids: list[int]
    """New tokens, including the end-of-turn token when the model emitted it."""
    logprobs: list[float]
    """Sampler log-probability of each new token under the distribution it was drawn from (after
    temperature / top-k / top-p); for greedy decoding, of the untempered distribution."""
    text: str
    """Decoded text without special tokens (what goes to ``env.step``)."""
    finished: bool
    """Whether the model ended the turn itself (end-of-turn token) rather than hitting the token cap."""


def encode_text(processor, text: str, images: list) -> list[int]:
    """Token ids of rendered chat text whose image placeholders are expanded for ``images`` (in order)."""
    if images:
        return processor(text=[text], images=list(images), add_special_tokens=False)["input_ids"][0]
    return processor.tokenizer(text, add_special_tokens=False)["input_ids"]


def image_inputs(processor, images: list, cache: dict | None):
    """``(pixel_values, image_grid_thw)`` of a list of images, memoised per image object in ``cache``.

    GRPO passes one cache to the generation of every turn and to the training forward of the same batch,
    so each image is preprocessed once.
    """
    import torch

    rows, grids = [], []
    for img in images:
        key = id(img)
        if cache is not None and key in cache:
            pv, grid = cache[key][1], cache[key][2]
        else:
            out = processor.image_processor(images=[img], return_tensors="pt")
            pv, grid = out["pixel_values"], out["image_grid_thw"]
            if cache is not None:
                cache[key] = (img, pv, grid)  # keep img alive so its id() stays unique
        rows.append(pv)
        grids.append(grid)
    return torch.cat(rows), torch.cat(grids)


def _model_inputs(model, processor, contexts: Sequence[Sequence[int]], images: Sequence[list],
                  image_cache: dict | None) -> dict:
    """Left-padded ``input_ids`` / ``attention_mask`` plus the image tensors, checked against the placeholders."""
    import torch

    image_token_id = model.config.image_token_id
    width = max(len(c) for c in contexts)
    input_ids = torch.full((len(contexts), width), processor.tokenizer.pad_token_id, dtype=torch.long)
    attention = torch.zeros((len(contexts), width), dtype=torch.long)
    for i, ctx in enumerate(contexts):
        input_ids[i, width - len(ctx):] = torch.tensor(list(ctx), dtype=torch.long)
        attention[i, width - len(ctx):] = 1
    inputs = {"input_ids": input_ids, "attention_mask": attention}
    flat = [img for imgs in images for img in imgs]
    n_placeholders = int((input_ids == image_token_id).sum())
    if flat:
        pv, grid = image_inputs(processor, flat, image_cache)
        merge = getattr(processor.image_processor, "merge_size", 2) ** 2
        if int(grid.prod(-1).sum()) // merge != n_placeholders:
            raise PolicyError(f"{len(flat)} images give {int(grid.prod(-1).sum()) // merge} image tokens but the "
                              f"contexts hold {n_placeholders} placeholders")
        inputs["pixel_values"], inputs["image_grid_thw"] = pv, grid
        inputs["mm_token_type_ids"] = (input_ids == image_token_id).long()
    elif n_placeholders:
        raise PolicyError(f"the contexts hold {n_placeholders} image placeholders but no images were given")
    device = next(model.parameters()).device
    return {k: v.to(device) for k, v in inputs.items()}


def generate_turns(model, processor, contexts: Sequence[Sequence[int]], images: Sequence[list],
                   max_new_tokens: int, do_sample: bool = True, temperature: float = 0.7, top_p: float = 1.0,
                   top_k: int = 0, image_cache: dict | None = None, generation_config=None) -> list[Generation]:
    """Continue each token sequence by one assistant turn.

    Args:
        model: a transformers image-text-to-text model.
        processor: its processor (tokenizer + image processor).
        contexts: per conversation, the token ids so far, ending with the assistant generation prompt.
        images: per conversation, every image whose placeholder occurs in its context, in order.
        max_new_tokens: the per-turn token cap.
        do_sample: sample (``True``) or decode greedily.
        temperature: sampling temperature.
        top_p: nucleus threshold (1.0 disables).
        top_k: top-k (0 disables; transformers' own default would be 50, which TIS would then have to undo).
        image_cache: optional dict reused across turns so each image is preprocessed once.
        generation_config: a ready ``GenerationConfig`` (overrides the sampling arguments; max_new_tokens
            still applies).

    Returns:
        One :class:`Generation` per context; a turn ends at the tokenizer's EOS or
        :data:`~trainers.chat.END_OF_TURN`, or at the cap.

    Raises:
        PolicyError: ``contexts`` and ``images`` differ in length, or the images do not fill the placeholders.
    """
    import torch
    from transformers import GenerationConfig

    if len(contexts) != len(images):
        raise PolicyError(f"{len(contexts)} contexts but {len(images)} image lists")
    if not contexts:
        return []
    tok = processor.tokenizer
    end_ids = {tok.eos_token_id, tok.convert_tokens_to_ids(END_OF_TURN)}
    inputs = _model_inputs(model, processor, contexts, images, image_cache)
    if generation_config is None:
        generation_config = GenerationConfig(
            do_sample=do_sample, temperature=temperature if do_sample else None,
            top_p=top_p if do_sample else None, top_k=top_k if do_sample else None,  # 0 = off (not the default 50)
            pad_token_id=tok.pad_token_id, eos_token_id=sorted(end_ids), suppress_tokens=[model.config.image_token_id],
        )
    with torch.no_grad():
        out = model.generate(**inputs, generation_config=generation_config, max_new_tokens=max_new_tokens,
                             output_scores=True, return_dict_in_generate=True, disable_compile=True)
    new = out.sequences[:, inputs["input_ids"].shape[1]:]
    logps = torch.stack([torch.log_softmax(s.float(), dim=-1) for s in out.scores], dim=1) if out.scores else None
    results = []
    for i in range(len(contexts)):
        ids, lps, finished = [], [], False
        for j, t in enumerate(new[i].tolist()):
            ids.append(t)
            lps.append(float(logps[i, j, t]))
            if t in end_ids:
                finished = True
                break
        results.append(Generation(ids, lps, tok.decode(ids, skip_special_tokens=True), finished))
    return results

"""Load any transformers image-text-to-text checkpoint (hub id or local path) with the project's chat template.

``model: "Qwen/Qwen2.5-VL-3B-Instruct"`` in a config loads that checkpoint; ``model: "tiny:DIR"`` builds the
tiny random-init VLM of :mod:`trainers.tiny` into ``DIR`` first (once) and loads it, so CPU configs run
from a fresh clone with nothing downloaded. ``tiny@PX:DIR`` builds it with a processor that resizes every image to
``PX`` x ``PX`` (a multiple of 28; ``tiny:`` is ``tiny@112:``, 16 LM tokens per image; ``tiny@28:`` 1 token).
"""

from __future__ import annotations

from pathlib import Path

from trainers.chat import install_chat_template

TINY_PREFIX = "tiny:"


def parse_tiny(model: str) -> tuple[str, int] | None:
    """``(DIR, image side)`` of a ``tiny:DIR`` / ``tiny@PX:DIR`` spec, or None for any other model.

    Raises:
        ValueError: a ``tiny@`` spec whose size is not a positive multiple of 28 (patch 14 x merge 2).
    """
    if model.startswith(TINY_PREFIX):
        return model[len(TINY_PREFIX):], 112
    if model.startswith("tiny@") and ":" in model:
        size, path = model[len("tiny@"):].split(":", 1)
        if not (size.isdigit() and int(size) > 0 and int(size) % 28 == 0):
            raise ValueError(f"model: {model!r}: expected tiny@PX:DIR with PX a positive multiple of 28")
        return path, int(size)
    return None


def resolve_model_path(model: str) -> str:
    """Return a loadable id/path; for ``tiny:DIR`` build the tiny VLM into ``DIR`` if it is not there yet.

    Raises:
        ValueError: ``DIR`` holds a tiny VLM built for another image size than the spec asks.
    """
    tiny = parse_tiny(model)
    if tiny is None:
        return model
    from trainers.tiny import build_tiny_vlm, built_image_size

    path, size = tiny
    out = build_tiny_vlm(Path(path), image_size=size)
    if built_image_size(out) != size:
        raise ValueError(f"model: {model!r}: {path} holds a tiny VLM built for {built_image_size(out)}-px images; "
                         f"use another DIR or tiny@{built_image_size(out)}:{path}")
    return str(out)


def load_processor(model: str):
    """``AutoProcessor.from_pretrained`` with :data:`~trainers.chat.CHAT_TEMPLATE` installed and left padding."""
    import trainers.tiny  # noqa: F401  (registers the image-only processor class used by tiny checkpoints)
    from transformers import AutoProcessor

    processor = AutoProcessor.from_pretrained(resolve_model_path(model))
    install_chat_template(processor)
    processor.tokenizer.padding_side = "left"
    return processor


def load_model(model: str, dtype: str = "float32", attn_implementation: str | None = None):
    """``AutoModelForImageTextToText.from_pretrained`` for a hub id, a local path or ``tiny:DIR``.

    Args:
        model: hub id, local directory, or ``tiny:DIR``.
        dtype: ``"float32"`` (CPU), ``"bfloat16"`` (GPU) or ``"auto"``.
        attn_implementation: e.g. ``"sdpa"`` or ``"flash_attention_2"``; ``None`` lets transformers choose.
    """
    import torch
    from transformers import AutoModelForImageTextToText

    kwargs = {"dtype": dtype if dtype == "auto" else getattr(torch, dtype)}
    if attn_implementation:
        kwargs["attn_implementation"] = attn_implementation
    return AutoModelForImageTextToText.from_pretrained(resolve_model_path(model), **kwargs)

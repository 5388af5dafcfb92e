"""Load any transformers image-text-to-text checkpoint (hub id or local path) with the project's chat template.

``model: "Qwen/Qwen2.5-VL-3B-Instruct"`` in a config loads that checkpoint; ``model: "tiny:DIR"`` builds the
tiny random-init VLM of :mod:`trainers.tiny` into ``DIR`` first (once) and loads it, so CPU configs run
from a fresh clone with nothing downloaded.
"""

from __future__ import annotations

from pathlib import Path

from trainers.chat import install_chat_template

TINY_PREFIX = "tiny:"


def resolve_model_path(model: str) -> str:
    """Return a loadable id/path; for ``tiny:DIR`` build the tiny VLM into ``DIR`` if it is not there yet."""
    if model.startswith(TINY_PREFIX):
        from trainers.tiny import build_tiny_vlm

        return str(build_tiny_vlm(Path(model[len(TINY_PREFIX):])))
    return model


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

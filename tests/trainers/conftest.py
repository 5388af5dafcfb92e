"""Shared fixtures for the trainer tests: one tiny VLM per session, built offline."""

import pytest


@pytest.fixture(scope="session")
def tiny_vlm_dir(tmp_path_factory):
    """Directory of a freshly built tiny Qwen2.5-VL (random init, local tokenizer, 112 px images)."""
    from trainers.tiny import build_tiny_vlm

    return build_tiny_vlm(tmp_path_factory.mktemp("tiny_vlm"), seed=0, image_size=112)

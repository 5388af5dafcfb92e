"""Shared fixtures for the trainer tests: one tiny VLM per session, built offline."""

import pytest
import torch


@pytest.fixture(autouse=True)
def _one_torch_thread():
    """Trainer tests run with one torch thread: on the shared 2-core machine two OpenMP threads spin-waiting
    for each other made the tiny model's forward ~15x slower. Restored afterwards for other test packages."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="session")
def tiny_vlm_dir(tmp_path_factory):
    """Directory of a freshly built tiny Qwen2.5-VL (random init, local tokenizer, 112 px images)."""
    from trainers.tiny import build_tiny_vlm

    return build_tiny_vlm(tmp_path_factory.mktemp("tiny_vlm"), seed=0, image_size=112)

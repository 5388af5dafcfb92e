"""Shared fixtures of the task tests: a small hand-made task (no renderer) and the realdata path."""

from pathlib import Path

import numpy as np
import pytest

from gizmo_gym.pose import PoseState
from gizmo_gym.tasks.format import Frame, Task
from gizmo_gym.tasks.meshes import box_mesh

REALDATA = Path(__file__).resolve().parents[2] / ".." / "shared" / "realdata"


def make_small_task(task_id: str = "unit-0000001", with_optional: bool = True) -> Task:
    rng = np.random.default_rng(0)
    h, w = 24, 32
    K = np.array([[30.0, 0, (w - 1) / 2], [0, 30.0, (h - 1) / 2], [0, 0, 1]])
    c2w = np.eye(4)
    c2w[:3, 3] = [0.1, -0.2, 0.05]
    mask = np.zeros((h, w), dtype=bool)
    mask[5:15, 8:20] = True
    frames = [
        Frame(rgb=rng.integers(0, 256, (h, w, 3), dtype=np.uint8), depth=rng.uniform(0, 2, (h, w)).astype(np.float32),
              K=K, cam_to_world=c2w, mask=mask if with_optional else None,
              box2d=np.array([8.0, 5.0, 20.0, 15.0]) if with_optional else None),
        Frame(rgb=np.zeros((h, w, 3), np.uint8), depth=np.zeros((h, w), np.float32), K=K.copy(), cam_to_world=np.eye(4)),
    ]
    box = box_mesh([0, 0, 0], [1, 1, 1])
    return Task(
        task_id=task_id,
        scene_points=rng.normal(size=(500, 3)).astype(np.float32),
        scene_colors=rng.integers(0, 256, (500, 3), dtype=np.uint8),
        frames=frames,
        category="mug",
        referring_text="the red mug — ünïcode ok",
        asset_vertices=box.vertices.astype(np.float32),
        asset_faces=box.faces,
        asset_colors=rng.integers(0, 256, (8, 3), dtype=np.uint8) if with_optional else None,
        target=PoseState(center=[0.1, 0.2, 0.3], rotation=np.eye(3), size=[0.1, 0.2, 0.3]),
        initial=PoseState(center=[0.15, 0.2, 0.3], rotation=np.eye(3)[[1, 0, 2]] * [1, 1, -1], size=[0.1, 0.25, 0.3]),
        initializer="random",
        mismatch="exact",
        symmetry={"type": "continuous", "axis": [0.0, 0.0, 1.0]} if with_optional else None,
        object_points=rng.normal(size=(64, 3)).astype(np.float32),
        dataset="synthetic-room",
        provenance={"seed": 1, "nested": {"a": [1, 2.5]}},
    )


@pytest.fixture
def small_task() -> Task:
    return make_small_task()

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="session")
def task_dir(tmp_path_factory):
    """Two generated tasks (one small scene, configs/eval/tiny_tasks.yaml) saved as task files."""
    from gizmo_gym.tasks import TaskGenConfig, generate_task, save_task, task_path

    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    cfg = TaskGenConfig.from_yaml(REPO / "configs" / "eval" / "tiny_tasks.yaml")
    out = tmp_path_factory.mktemp("eval_tasks")
    for seed in (0, 1):
        task = generate_task(cfg, seed)
        save_task(task, task_path(out, task.task_id))
    return out


@pytest.fixture(scope="session")
def tasks(task_dir):
    from gizmo_gym.tasks import TaskSet

    ts = TaskSet(task_dir)
    return [ts[i] for i in range(len(ts))]


"""``first_task``: a split of the same task family disjoint from the test tasks ``0 .. num - 1``."""

import pytest

from gizmo_gym.errors import ConfigError, TaskError
from gizmo_gym.tasks import TaskGenConfig, generate_task
from trainers.episodes import TaskSource
from trainers.evaluate import EvalConfig

SKILL = "configs/tasks/skill.yaml"


def test_generated_tasks_start_at_the_first_seed():
    gen = TaskGenConfig.from_yaml(SKILL)
    val = TaskSource(SKILL, num=2, first=900_000)
    assert [val[k].task_id for k in range(2)] == [generate_task(gen, 900_000 + k).task_id for k in range(2)]
    assert val[1].task_id == "skill-0900001" and TaskSource(SKILL, num=2)[1].task_id == "skill-0000001"


def test_task_directories_start_at_the_first_file(tmp_path):
    from gizmo_gym.tasks import save_task

    gen = TaskGenConfig.from_yaml(SKILL)
    for s in range(3):
        t = generate_task(gen, s)
        save_task(t, tmp_path / f"{t.task_id}.task.npz")
    src = TaskSource(str(tmp_path), first=1)
    assert len(src) == 2 and [src[k].task_id for k in range(2)] == ["skill-0000001", "skill-0000002"]
    with pytest.raises(TaskError, match="first_task: 3 is past the last of the 3 tasks"):
        TaskSource(str(tmp_path), first=3)


def test_first_task_is_checked():
    with pytest.raises(ConfigError, match="first_task: expected an integer from 0"):
        EvalConfig(first_task=-1).validate()

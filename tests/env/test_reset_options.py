"""``reset(options=...)`` accepts exactly what docs/env.md lists and rejects the rest with one ``ConfigError``;
``initializer`` keeps an ``x0`` that already comes from it (stored and generated tasks reproduce exactly)."""

import gymnasium as gym
import numpy as np
import pytest

import gizmo_gym  # noqa: F401  (registers the env)
from gizmo_gym.errors import ConfigError

S = 48
SOURCE = r"reset options\.task: expected a Task, an index from 0 to 1 or a task id of task_source, got "
GENERATED = r"reset options\.task: expected a Task or a generator seed \(an integer >= 0\), got "


@pytest.fixture(scope="module")
def env(tasks):
    e = gym.make("GizmoPlacement-v0", tasks=tasks, image_size=S)
    yield e
    e.close()


@pytest.mark.parametrize("options, match", [
    ({"task": "abc"}, SOURCE + "'abc'"),               # an unknown id (once a raw ValueError)
    ({"task": float("nan")}, SOURCE + "nan"),
    ({"task": [0]}, SOURCE + r"\[0\]"),
    ({"task": 2}, SOURCE + "2"),                       # out of range (once a raw IndexError)
    ({"task": -1}, SOURCE + "-1"),                     # once silently the last task
    ({"task": 1.7}, SOURCE + "1.7"),                   # once silently task 1
    ({"task": True}, SOURCE + "True"),                 # once silently task 1
    ({"task": np.bool_(False)}, SOURCE + r"np\.False_"),
    ({"taks": 0}, r"reset options: unknown key\(s\) \['taks'\]; known: \['task'\]"),  # once ignored
    ([("task", 0)], r"reset options: expected a dict such as \{'task': 0\} or None, got list"),
])
def test_bad_reset_options_name_the_option_and_what_is_allowed(env, options, match):
    obs0, info0 = env.reset(seed=0, options={"task": 0})
    with pytest.raises(ConfigError, match="^" + match + "$"):
        env.reset(seed=1, options=options)
    # nothing changed: the episode of the last good reset goes on
    assert env.unwrapped.task.task_id == info0["task_id"] and env.step("<stop>{}</stop>")[4]["turn"] == 1


def test_good_reset_options_pick_the_documented_task(env, tasks):
    ids = [t.task_id for t in tasks]
    assert ids[0] != ids[1]
    for options, want in [({"task": 1}, 1), ({"task": np.int64(0)}, 0), ({"task": ids[1]}, 1), ({"task": tasks[0]}, 0),
                          ({"task": None}, None), ({}, None), (None, None)]:
        obs, info = env.reset(seed=0, options=options)
        if want is not None:
            assert info["task_id"] == ids[want]
    # an unseeded-option draw comes from np_random: seeds 0..5 reach both tasks
    assert {env.reset(seed=s)[1]["task_id"] for s in range(6)} == set(ids)


@pytest.mark.parametrize("task, shown", [(-1, "-1"), (2.0, r"2\.0"), ("3", "'3'"), (True, "True"), ([1], r"\[1\]")])
def test_generated_tasks_take_a_task_or_a_non_negative_seed(task, shown):
    env = gym.make("GizmoPlacement-v0", image_size=S)
    with pytest.raises(ConfigError, match="^" + GENERATED + shown + "$"):
        env.reset(options={"task": task})
    env.close()


def test_generated_tasks_keep_the_generators_x0_and_stored_tasks_their_own(tasks):
    from gizmo_gym.tasks import generate_task

    # generated tasks: the generator draws x0 with the env's initializer from the task seed, and the env keeps
    # it, so task k is the same episode for every reset seed (and equals generate_task(task_config, k))
    env = gym.make("GizmoPlacement-v0", image_size=S, initializer="boxer")
    want = generate_task(env.unwrapped.task_config, 3)
    assert want.initializer == "boxer"
    for seed in (1, 2):
        info = env.reset(seed=seed, options={"task": 3})[1]
        assert info["initializer"] == "boxer" and info["pose"] == want.initial.to_dict()
    # ... and the reset seed changes the start pose through the task it draws
    a, b = (env.reset(seed=s)[1] for s in (1, 2))
    assert a["task_id"] != b["task_id"] and a["pose"] != b["pose"]
    env.close()
    # stored tasks whose x0 comes from the requested initializer keep it for every seed
    assert {t.initializer for t in tasks} == {"random"}
    env = gym.make("GizmoPlacement-v0", tasks=tasks, image_size=S, initializer="random")
    for seed in (1, 2):
        assert env.reset(seed=seed, options={"task": 1})[1]["pose"] == tasks[1].initial.to_dict()
    env.close()

"""Env fuzzing: random valid and invalid actions across resets keep every documented invariant.

- rewards lie in the documented set {0} ∪ {4/8, ..., 9/8} at the end of an episode and are 0 before;
- the info has one schema: the same nested keys with the same value types at every step of every episode;
- the pose stays finite and inside the documented size bounds, the rotation orthonormal.
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import gizmo_gym  # noqa: F401
from gizmo_gym.pose import AXIS_PERMUTATIONS, SIZE_MAX_M, SIZE_MIN_M

REWARDS = {0.0} | {k / 8 for k in range(4, 10)}


def _schema(value, path=""):
    """Flattened (path, type name) pairs; numbers count as one type (int and float are both 'number')."""
    if isinstance(value, dict):
        return sorted(p for k, v in value.items() for p in _schema(v, f"{path}.{k}"))
    kind = "bool" if isinstance(value, bool) else "number" if isinstance(value, (int, float)) else \
        "str-or-none" if value is None or isinstance(value, str) else type(value).__name__
    return [(path, kind)]


number = st.one_of(st.floats(min_value=-200, max_value=200),  # in and beyond the bounds, plus non-finite values
                   st.sampled_from([math.nan, math.inf, -math.inf]))
axis_vals = st.fixed_dictionaries({}, optional={"x": number, "y": number, "z": number})
update = st.builds(lambda r, t, s: "<update_pose>" + __import__("json").dumps(
    {k: v for k, v in (("rotate", r), ("translate", t), ("scale", s)) if v}) + "</update_pose>",
    axis_vals, axis_vals, axis_vals)
permute = st.sampled_from(sorted(AXIS_PERMUTATIONS) + [("x", "x")]).map(
    lambda p: f'<permute_axis>{{"x":"{p[0]}","z":"{p[1]}"}}</permute_axis>')
action = st.one_of(update, permute, st.just("<switch_obs>permute_axis</switch_obs>"), st.just("<stop>{}</stop>"),
                   st.text(max_size=60))


@pytest.fixture(scope="module")
def env():
    from gizmo_gym.tasks import default_config, generate_task

    # four generated tasks (a room and a clutter scene, two symmetric objects), drawn by the reset seed;
    # generating a new scene at every reset would spend the test's time in the generator, not the env
    cfg = default_config()
    tasks = [generate_task(cfg, s) for s in (0, 1, 7, 40)]
    e = gym.make("GizmoPlacement-v0", tasks=tasks, image_size=32, invalid_action="reject", max_turns=4)
    yield e
    e.close()


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 3), actions=st.lists(action, min_size=1, max_size=6))
def test_random_episodes_keep_rewards_schema_and_pose_valid(env, seed, actions):
    obs, info = env.reset(seed=seed)
    schema = _schema(info)
    done = False
    for a in actions:
        if done:
            obs, info = env.reset(seed=seed + 1)
            done = False
        obs, r, term, trunc, info = env.step(a)
        done = term or trunc
        assert _schema(info) == schema
        assert r in REWARDS and (done or r == 0.0)
        assert env.observation_space.contains(obs)
        pose = info["pose"]
        size = np.asarray(pose["size"])
        rot = np.asarray(pose["rotation"])
        assert all(math.isfinite(x) for x in [*pose["center"], *size, *rot.ravel()])
        assert np.all(size >= SIZE_MIN_M - 1e-12) and np.all(size <= SIZE_MAX_M + 1e-12)
        np.testing.assert_allclose(rot @ rot.T, np.eye(3), atol=1e-9)
        assert all(math.isfinite(v) for v in info["metrics"].values())

"""Vector envs with mixed actions (sync and async): the batch equals the single envs stepped alike, and close() returns.

The info of every step has one schema (the same keys and value types whatever the action), so Gymnasium can stack
the infos of envs that took different kinds of action. The async case runs in a subprocess so that a hang in
``close()`` fails the test (by the subprocess timeout) instead of blocking the suite.
"""

from __future__ import annotations

import subprocess
import sys
import textwrap

import gymnasium as gym
import numpy as np
import pytest

import gizmo_gym  # noqa: F401

S = 48
ACTIONS = [  # per step: env 0, env 1 -- different kinds of action in one batch, valid and invalid
    ('<update_pose>{"rotate":{"z":5.0}}</update_pose>', '<update_pose>{"translate":{"x":0.1}}</update_pose>'),
    ('<switch_obs>permute_axis</switch_obs>', '<update_pose>{"scale":{"y":0.05}}</update_pose>'),
    ('<permute_axis>{"x":"y","z":"z"}</permute_axis>', 'not an action'),
]


def _single_env_trace(seed: int, actions: list[str]) -> list[tuple]:
    env = gym.make("GizmoPlacement-v0", image_size=S, invalid_action="reject")
    env.reset(seed=seed)
    out = []
    for a in actions:
        obs, r, term, trunc, info = env.step(a)
        out.append((r, term, trunc, info["action"]["valid"], info["action"]["name"], info["metrics"]["giou_3d"],
                    obs["images"].copy()))
    env.close()
    return out


def test_sync_vector_env_steps_mixed_actions_like_single_envs():
    envs = gym.make_vec("GizmoPlacement-v0", num_envs=2, vectorization_mode="sync", image_size=S,
                        invalid_action="reject")
    try:
        envs.reset(seed=[11, 12])
        batch = []
        for pair in ACTIONS:
            obs, r, term, trunc, info = envs.step(np.array(pair, dtype=object))
            batch.append((r.copy(), term.copy(), trunc.copy(), info, obs["images"].copy()))
    finally:
        envs.close()
    for i, seed in enumerate((11, 12)):
        single = _single_env_trace(seed, [p[i] for p in ACTIONS])
        for t, (r, term, trunc, valid, name, giou, images) in enumerate(single):
            br, bterm, btrunc, binfo, bimages = batch[t]
            assert (br[i], bterm[i], btrunc[i]) == (r, term, trunc)
            assert bool(binfo["action"]["valid"][i]) is valid and binfo["action"]["name"][i] == name
            assert binfo["metrics"]["giou_3d"][i] == giou
            np.testing.assert_array_equal(bimages[i], images)
    assert [bool(v) for v in batch[2][3]["action"]["valid"]] == [True, False]


ASYNC_SCRIPT = textwrap.dedent(f"""
    import json, sys
    import gymnasium as gym, numpy as np
    import gizmo_gym
    actions = {ACTIONS!r}
    envs = gym.make_vec("GizmoPlacement-v0", num_envs=2, vectorization_mode="async", image_size={S},
                        invalid_action="reject", vector_kwargs={{"context": "spawn"}})
    envs.reset(seed=[11, 12])
    rows = []
    for pair in actions:
        obs, r, term, trunc, info = envs.step(np.array(pair, dtype=object))
        rows.append({{"r": r.tolist(), "valid": [bool(v) for v in info["action"]["valid"]],
                      "giou": info["metrics"]["giou_3d"].tolist()}})
    envs.close()
    print("RESULT" + json.dumps(rows))
""")


@pytest.mark.slow
def test_async_vector_env_steps_mixed_actions_and_closes():
    run = subprocess.run([sys.executable, "-c", ASYNC_SCRIPT], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-3000:]
    import json

    rows = json.loads(run.stdout.split("RESULT", 1)[1])
    for i, seed in enumerate((11, 12)):
        single = _single_env_trace(seed, [p[i] for p in ACTIONS])
        assert [row["r"][i] for row in rows] == [s[0] for s in single]
        assert [row["valid"][i] for row in rows] == [s[3] for s in single]
        assert [row["giou"][i] for row in rows] == [s[5] for s in single]


ERROR_SCRIPT = textwrap.dedent(f"""
    import gymnasium as gym, numpy as np
    import gizmo_gym
    from gizmo_gym.errors import ConfigError
    envs = gym.make_vec("GizmoPlacement-v0", num_envs=2, vectorization_mode="async", image_size={S},
                        vector_kwargs={{"context": "spawn"}})
    envs.reset(seed=0)
    try:
        obs, r, term, trunc, info = envs.step(np.array([123, "<stop>{{}}</stop>"], dtype=object))  # 123: invalid
        print("STEP", [bool(v) for v in info["action"]["valid"]], info["action"]["reason"][0])
        try:
            envs.reset(options={{"taks": 0}})  # raises in both workers, which then shut down
        except ConfigError as e:
            print("RESET-ERROR", e)
    finally:
        envs.close()
    print("CLOSED")
""")


@pytest.mark.slow
def test_async_vector_env_close_returns_after_a_worker_step_and_a_worker_error():
    run = subprocess.run([sys.executable, "-c", ERROR_SCRIPT], capture_output=True, text=True, timeout=300)
    assert run.stdout.splitlines()[-3:] == [
        "STEP [False, True] an action must be text, got int",
        "RESET-ERROR reset options: unknown key(s) ['taks']; known: ['task']",
        "CLOSED"], run.stderr[-3000:]

"""The README's main job, ``python -m expert --out DIR``: what it says it writes, and that what it records is true.

The episode is re-played action by action in a fresh ``gym.make("GizmoPlacement-v0")`` with the same seed; every
recorded turn's metrics, levels and reward must equal the replay's exactly (JSON keeps a float's repr).
"""

from __future__ import annotations

import json
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
from PIL import Image

import gizmo_gym  # noqa: F401  (registers the env id)


@pytest.fixture(scope="module")
def episode_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("episode")
    run = subprocess.run([sys.executable, "-m", "expert", "--out", str(out)], capture_output=True, text=True,
                         timeout=600)
    assert run.returncode == 0, run.stderr[-2000:]
    assert f"frames in {out}/" in run.stdout
    return out


def test_main_job_writes_episode_frames_and_page(episode_dir):
    ep = json.loads((episode_dir / "episode.json").read_text())
    turns = ep["turns"]
    assert len(turns) >= 2 and "action" not in turns[-1]  # the last record is the state after the final action
    frames = sorted(episode_dir.glob("turn_*.png"))
    assert [p.name for p in frames] == [f"turn_{t:02d}.png" for t in range(len(turns))]
    first = np.asarray(Image.open(frames[0]))
    assert first.ndim == 3 and first.shape[2] == 3 and first.std() > 10  # a real picture, not a blank frame
    page = (episode_dir / "index.html").read_text()
    for t in turns[:-1]:
        assert f"turn_{t['turn']:02d}.png" in page
    # the expert (no injection) ends with stop at the target: the top reward level, 9/8
    assert turns[-2]["action"].strip().startswith("<stop>") and ep["final_reward"] == 9 / 8


def test_main_job_metrics_equal_a_replay(episode_dir):
    ep = json.loads((episode_dir / "episode.json").read_text())
    env = gym.make("GizmoPlacement-v0")
    obs, info = env.reset(seed=0)
    assert env.unwrapped.task.task_id == ep["task_id"]
    turns = ep["turns"]
    assert info["metrics"] == turns[0]["metrics"] and info["levels"] == turns[0]["levels"]
    assert obs["prompt"] == turns[0]["prompt"]
    reward = None
    for rec, nxt in zip(turns[:-1], turns[1:]):
        obs, reward, terminated, truncated, info = env.step(rec["action"])
        assert reward == rec["reward"]
        assert info["metrics"] == nxt["metrics"], f"turn {nxt['turn']}: metrics differ from the replay"
        assert info["levels"] == nxt["levels"]
    assert terminated and reward == ep["final_reward"]
    env.close()

"""``--blank-images``: the same episodes with every image the policy sees replaced by one constant grey image."""

from __future__ import annotations

import numpy as np

from gizmo_gym.env_config import make_env
from trainers.episodes import BLANK_LEVEL, initial_pose, run_episode
from trainers.evaluate import _parser, config_from_args
from trainers.policies import Policy


class Recorder(Policy):
    """Looks at its images (``needs_images``), keeps them, and rotates once then stops."""

    needs_images = True

    def __init__(self):
        self.seen = []

    def reset(self, seed=None):
        self.turn = 0

    def act(self, obs):
        self.seen.append([np.asarray(im) for im in obs.images])
        self.turn += 1
        return '<update_pose>{"rotate":{"z":3.0}}</update_pose>' if self.turn == 1 else "<stop>{}</stop>"


def _episode(tasks, blank):
    env = make_env(image_size=48)
    policy = Recorder()
    x0, name = initial_pose(tasks[0], 0, "sam3d", 0)
    rec = run_episode(env, policy, tasks[0], x0, name, seed=3, blank_images=blank)
    env.close()
    return rec, policy.seen


def test_blank_images_reach_the_policy_as_constant_images_and_change_nothing_else(tasks):
    rec, seen = _episode(tasks, blank=False)
    rec_b, seen_b = _episode(tasks, blank=True)
    assert len(seen) == len(seen_b) == 2  # two turns, and the second turn sees the images of both observations
    for turn, turn_b in zip(seen, seen_b):
        assert len(turn) == len(turn_b) > 0
        for im, im_b in zip(turn, turn_b):
            assert im.shape == im_b.shape and im.std() > 1  # the real images carry content ...
            assert np.all(im_b == BLANK_LEVEL)  # ... the blanked ones none
    drop = ("wall_s",)
    assert {k: v for k, v in rec.items() if k not in drop} == {k: v for k, v in rec_b.items() if k not in drop}


def test_the_flag_sets_the_config_and_labels_the_run():
    a = _parser().parse_args(["--policy", "hf:/some/ckpt", "--blank-images", "--out", "/tmp/x"])
    assert config_from_args(a).blank_images is True
    a = _parser().parse_args(["--policy", "hf:/some/ckpt", "--out", "/tmp/x"])
    assert config_from_args(a).blank_images is False


def test_a_blanked_run_is_labelled_in_its_results(task_dir):
    from trainers.evaluate import EvalConfig, evaluate

    cfg = EvalConfig(policy="noop", tasks=str(task_dir), num=1, initializers=["sam3d"], blank_images=True)
    cfg.env = cfg.env.replace(image_size=32)
    meta = evaluate(cfg, progress=False)["meta"]
    assert meta["policy"] == "noop (images blanked)" and meta["config"]["blank_images"] is True

"""The diagnostic initializers ``yaw`` and ``shift`` and the skill task family (configs/tasks/skill.yaml)."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gizmo_gym.errors import TaskError
from gizmo_gym.pose import PoseState
from gizmo_gym.tasks import TaskGenConfig
from gizmo_gym.tasks.initializers import ALL_INITIALIZERS, INITIALIZERS, InitializerConfig, make_initial_pose


def _target(seed: int) -> PoseState:
    rng = np.random.default_rng(seed)
    return PoseState(center=rng.normal(size=3), rotation=Rotation.random(random_state=seed).as_matrix(),
                     size=rng.uniform(0.05, 0.3, 3))


@pytest.mark.parametrize("axis,deg", [("z", 45.0), ("x", 30.0), ("y", 120.0)])
def test_yaw_is_an_exact_turn_about_the_local_axis(axis, deg):
    """x0 = x* turned by exactly +-deg about its own local axis (scipy's rotation as the reference, 1e-12)."""
    cfg = InitializerConfig(yaw_deg=deg, yaw_axis=axis)
    signs = []
    for seed in range(40):
        t = _target(seed)
        x0 = make_initial_pose("yaw", t, np.random.default_rng(seed), config=cfg)
        rel = t.rotation.T @ x0.rotation  # the turn in the target's local frame
        sign = None
        for s in (1.0, -1.0):
            ref = Rotation.from_euler(axis, s * deg, degrees=True).as_matrix()
            if np.abs(rel - ref).max() < 1e-12:
                sign = s
        assert sign is not None, (seed, rel)
        signs.append(sign)
        np.testing.assert_array_equal(x0.center, t.center)
        np.testing.assert_allclose(x0.size, t.size, rtol=0, atol=0)
    assert 10 <= signs.count(1.0) <= 30  # both signs, roughly half each (fixed seeds: deterministic)


@pytest.mark.parametrize("axis,rel", [("x", 0.5), ("z", 0.2)])
def test_shift_is_an_exact_offset_along_the_local_axis(axis, rel):
    cfg = InitializerConfig(shift_rel=rel, shift_axis=axis)
    k = "xyz".index(axis)
    signs = []
    for seed in range(40):
        t = _target(seed)
        x0 = make_initial_pose("shift", t, np.random.default_rng(seed), config=cfg)
        local = t.rotation.T @ (x0.center - t.center)  # the offset in the target's frame
        sign = np.sign(local[k])
        np.testing.assert_allclose(local, sign * rel * t.size[k] * np.eye(3)[k], rtol=0, atol=1e-12)
        np.testing.assert_allclose(x0.rotation, t.rotation, rtol=0, atol=1e-12)  # re-orthonormalized only
        signs.append(sign)
    assert 10 <= signs.count(1.0) <= 30


def test_paper_initializers_unchanged():
    assert INITIALIZERS == ("random", "boxer", "any6d", "sam3d")
    assert ALL_INITIALIZERS == INITIALIZERS + ("yaw", "shift")


@pytest.mark.parametrize("bad,field", [({"yaw_deg": 0.0}, "yaw_deg"), ({"yaw_deg": 181.0}, "yaw_deg"),
                                       ({"yaw_axis": "w"}, "yaw_axis"), ({"shift_rel": 0.0}, "shift_rel"),
                                       ({"shift_axis": "q"}, "shift_axis")])
def test_yaw_config_errors_name_the_field(bad, field):
    with pytest.raises(TaskError, match=f"initializer_config.{field}"):
        TaskGenConfig(initializer="yaw", initializer_config=InitializerConfig(**bad))


def test_skill_family_right_sign_wins_noop_and_wrong_sign_lose():
    """On the skill family (shift) the expert's one edit scores 9/8, stopping at once and the opposite sign
    score 0 (mixed: both signs of the start occur in these tasks)."""
    import re

    from expert.policy import ExpertPolicy
    from gizmo_gym.env_config import EnvConfig, make_env

    env = make_env(EnvConfig(task_config="configs/tasks/skill.yaml", image_size=32, max_turns=2, ortho=False))
    expert, rewards, edits = ExpertPolicy(0), {"expert": [], "noop": [], "flipped": []}, set()
    for seed in range(6):
        for kind in rewards:
            env.reset(seed=seed)
            u = env.unwrapped
            act = expert.act(u.state, u.task.target, 2, u.task.symmetry)
            edits.add(act)
            if kind == "flipped":
                act = re.sub(r'"x":(-?)', lambda m: '"x":' + ("" if m.group(1) else "-"), act)
            steps = ["<stop>{}</stop>"] if kind == "noop" else [act, "<stop>{}</stop>"]
            for a in steps:
                _, r, *_ = env.step(a)
            rewards[kind].append(r)
    env.close()
    assert edits == {'<update_pose>{"translate":{"x":-0.50}}</update_pose>',
                     '<update_pose>{"translate":{"x":0.50}}</update_pose>'}
    assert rewards == {"expert": [1.125] * 6, "noop": [0.0] * 6, "flipped": [0.0] * 6}

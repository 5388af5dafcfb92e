"""trainers.baselines: scaled ICP recovers a pose it must recover, its actions reach the registration,
random actions are valid, the expert adapter and make_policy."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gizmo_gym.actions import ActionError, apply_action, format_action, parse_action
from gizmo_gym.metrics import rotation_error_deg
from gizmo_gym.pose import PoseState, transform_points
from gizmo_gym.tasks.meshes import canonicalize, load_ycb
from trainers.baselines import (
    ICPConfig, ICPPolicy, NoopPolicy, RandomPolicy, make_policy, register_asset, relabelled_starts, update_towards,
)
from trainers.policies import PolicyError, PolicyInput


@pytest.fixture(scope="module")
def drill():
    """The power drill (asymmetric) in the canonical frame, with surface samples and normals."""
    import trimesh

    mesh = load_ycb("035_power_drill")
    canon, _, _ = canonicalize(mesh.vertices)
    tm = trimesh.Trimesh(canon, mesh.faces, process=False)
    pts, face = trimesh.sample.sample_surface(tm, 3000, seed=5)
    return np.asarray(pts), np.asarray(tm.face_normals[face])


def _visible_half(target, pts, normals, cam):
    w = transform_points(target, pts)
    nw = (normals / target.size) @ target.rotation.T
    return w[((cam - w) * nw).sum(1) > 0]


@pytest.mark.parametrize("hypotheses", ["single", "relabel"])
def test_scaled_icp_recovers_a_small_offset_on_clean_points_of_the_exact_asset(drill, hypotheses):
    pts, normals = drill
    target = PoseState(center=[0.1, -0.05, 0.8], rotation=Rotation.from_euler("zxy", [30, -20, 50], degrees=True).as_matrix(),
                       size=[0.18, 0.06, 0.2])
    observed = _visible_half(target, pts[:1500], normals[:1500], cam=np.zeros(3))  # clean, camera-facing points only
    x0 = PoseState(center=target.center + [0.01, -0.008, 0.006],
                   rotation=target.rotation @ Rotation.from_euler("zxy", [6, -4, 3], degrees=True).as_matrix(),
                   size=target.size * [1.06, 0.95, 1.04])
    cfg = ICPConfig(hypotheses=hypotheses, coarse_iters=10, refine_iters=30)
    reg = register_asset(pts[1500:], normals[1500:], observed, x0, config=cfg)  # other samples than the observed ones
    assert rotation_error_deg(reg.pose.rotation, target.rotation) < 1.5
    assert np.linalg.norm(reg.pose.center - target.center) < 0.003
    assert np.abs(reg.pose.size / target.size - 1).max() < 0.05  # the depth extent is seen from one side only
    assert rotation_error_deg(x0.rotation, target.rotation) > 5  # it did move


def test_relabelled_starts_keep_the_world_box():
    from gizmo_gym.pose import box_corners

    x0 = PoseState(center=[0, 0, 1], rotation=Rotation.from_euler("z", 20, degrees=True).as_matrix(), size=[0.3, 0.2, 0.1])
    starts = relabelled_starts(x0)
    assert len(starts) == 24 and starts[0].allclose(x0)
    ref = np.sort(box_corners(x0).round(9), axis=0)
    for s in starts:
        assert np.allclose(np.sort(box_corners(s).round(9), axis=0), ref)
    assert len({tuple(s.rotation.round(6).ravel()) for s in starts}) == 24


def test_update_towards_reaches_the_goal_within_the_printed_precision():
    rng = np.random.default_rng(3)
    for i in range(50):
        x = PoseState(center=rng.normal(0, 1, 3), rotation=Rotation.random(random_state=i).as_matrix(), size=rng.uniform(0.05, 0.5, 3))
        g = PoseState(center=x.center + rng.normal(0, 0.05, 3), rotation=Rotation.random(random_state=100 + i).as_matrix(),
                      size=x.size * np.exp(rng.normal(0, 0.2, 3)))
        for _ in range(3):  # one turn, then at most two to remove the two-decimal rounding
            upd = update_towards(x, g)
            if upd is None:
                break
            x = apply_action(x, parse_action(format_action(upd)))
        assert rotation_error_deg(x.rotation, g.rotation) < 0.05
        assert np.abs(x.size / g.size - 1).max() < 0.01
        assert np.linalg.norm(x.center - g.center) < 0.01 * np.linalg.norm(g.size)
    assert update_towards(g, g) is None


class _FakeEnv:
    """Just what ICPPolicy reads: ``unwrapped.task`` (frames and asset), never the target."""

    def __init__(self, task):
        self.unwrapped = self
        self.task = task


def test_icp_policy_sends_updates_to_its_registration_then_stops(tasks):
    task = tasks[0]
    pol = ICPPolicy(ICPConfig(hypotheses="single"))
    pol.reset(0)
    x = task.initial
    names = []
    for turn in range(12):
        text = pol.act(PolicyInput([], [], {"pose": x.to_dict(), "turn": turn, "turns_left": 12 - turn}, _FakeEnv(task)))
        a = parse_action(text)
        names.append(a.name)
        if a.name == "stop":
            break
        x = apply_action(x, a)
    assert names[-1] == "stop" and 2 <= len(names) <= 4 and set(names[:-1]) == {"update_pose"}
    assert rotation_error_deg(x.rotation, pol.goal.rotation) < 0.05
    assert np.linalg.norm(x.center - pol.goal.center) < 0.01 * np.linalg.norm(pol.goal.size)


def test_random_policy_sends_only_valid_actions_and_is_seeded():
    pol = RandomPolicy(seed=0)
    texts = []
    for ep in range(20):
        pol.reset(ep)
        texts += [pol.act(PolicyInput([])) for _ in range(12)]
    names = [parse_action(t).name for t in texts]  # parse_action raises on an invalid one
    assert {"update_pose", "permute_axis", "switch_obs", "stop"} <= set(names)
    pol.reset(5)
    a = [pol.act(PolicyInput([])) for _ in range(12)]
    pol.reset(5)
    assert a == [pol.act(PolicyInput([])) for _ in range(12)]


def test_make_policy_names_and_privileged_inputs():
    assert NoopPolicy().act(PolicyInput([])) == "<stop>{}</stop>"
    for name in ("noop", "random", "expert", "icp", "icp-single"):
        assert make_policy(name).needs_images is False
    with pytest.raises(PolicyError, match="unknown policy"):
        make_policy("oracle")
    with pytest.raises(PolicyError, match="env"):
        make_policy("expert").act(PolicyInput([], info={"pose": None, "turns_left": 3}))


@pytest.mark.slow
def test_hf_policy_from_a_tiny_checkpoint_runs_an_episode(tasks, tmp_path):
    from gizmo_gym.env_config import EnvConfig, make_env
    from trainers.episodes import run_episode
    from trainers.tiny import build_tiny_vlm

    path = build_tiny_vlm(tmp_path / "tiny")
    pol = make_policy(f"hf:{path}")
    env = make_env(EnvConfig(max_turns=2, image_size=64, invalid_action="reject"))
    try:
        rec = run_episode(env, pol, tasks[0], tasks[0].initial, tasks[0].initializer, seed=0)
    finally:
        env.close()
    assert rec["turns"] == 2 and len(rec["actions"]) == 2  # a random model's text is rejected, turns still count
    assert all(isinstance(t, str) for t in rec["actions"])
    # the env judged each text as the grammar does; rejected texts leave the pose where it was
    valid = []
    for text in rec["actions"]:
        try:
            parse_action(text)
            valid.append(True)
        except ActionError:
            valid.append(False)
    assert [a["valid"] for a in rec["action_info"]] == valid
    assert rec["invalid_actions"] == valid.count(False)
    if not any(valid):
        assert PoseState.from_dict(rec["final_pose"]).allclose(tasks[0].initial, atol=1e-12)
        assert rec["stopped"] is False and rec["truncated"] is True


def test_the_icp_baseline_lives_in_trainers_icp_and_baselines_re_exports_it():
    import trainers.baselines as baselines
    import trainers.icp as icp

    assert all(getattr(baselines, name) is getattr(icp, name) for name in icp.__all__)
    pol = make_policy("icp-single", seed=3)
    assert type(pol) is icp.ICPPolicy and (pol.config.hypotheses, pol.config.seed) == ("single", 3)
    assert make_policy("icp").config.hypotheses == "relabel"

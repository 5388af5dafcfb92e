"""The privileged expert and DART injection on the pose alone (no rendering): fast, many episodes."""

import collections

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from expert.inject import PERMUTATION_ERRORS, UPDATE_ERRORS, InjectingExpert, corrupt_update, simulate_expert
from expert.policy import PRECISION, ExpertPolicy, nearest_symmetric_target
from gizmo_gym.actions import UpdatePose, apply_action, parse_action
from gizmo_gym.metrics import add_sb, box_giou_3d, diameter, rotation_error_deg
from gizmo_gym.pose import PoseState, transform_points
from gizmo_gym.tasks import INITIALIZERS, make_initial_pose

RNG = np.random.default_rng(11)
UNIT_BOX_SAMPLES = RNG.uniform(-0.5, 0.5, (600, 3))


def random_target(rng, i):
    return PoseState(center=rng.normal(0, 1, 3), rotation=Rotation.random(random_state=i).as_matrix(), size=rng.uniform(0.04, 0.6, 3))


def observed_points(target, rng):
    """Points on the target box's surface facing -z world (a crude 'seen' half), for any6d."""
    pts = rng.uniform(-0.5, 0.5, (800, 3))
    ax = rng.integers(3, size=800)
    pts[np.arange(800), ax] = np.sign(pts[np.arange(800), ax]) * 0.5
    w = transform_points(target, pts)
    return w[w[:, 2] < target.center[2] + 0.1 * target.size.max()]


def run(policy, x, target, max_turns=12, symmetry=None):
    names = []
    injected = []
    for t in range(max_turns):
        out = policy.act(x, target, max_turns - t, symmetry)
        text, inj = (out[0], out[1]) if isinstance(out, tuple) else (out, False)
        a = parse_action(text)  # every expert action parses with the env's grammar
        names.append(a.name)
        injected.append(inj)
        if a.name == "stop":
            return x, names, injected, True
        x = apply_action(x, a)
    return x, names, injected, False


def success(x, target):
    pts_x, pts_t = transform_points(x, UNIT_BOX_SAMPLES), transform_points(target, UNIT_BOX_SAMPLES)
    return add_sb(pts_x, pts_t) < 0.05 * diameter(pts_t) and rotation_error_deg(x.rotation, target.rotation) < 1.0


@pytest.mark.parametrize("init", INITIALIZERS)
def test_clean_expert_reaches_target_from_every_initializer(init):
    rng = np.random.default_rng(hash(init) % 2**32)
    ok, lengths, names = 0, collections.Counter(), collections.Counter()
    n = 500
    for i in range(n):
        tgt = random_target(rng, i)
        x0 = make_initial_pose(init, tgt, rng, observed_points=observed_points(tgt, rng))
        x, ns, _, stopped = run(ExpertPolicy(seed=i), x0, tgt)
        ok += stopped and success(x, tgt)
        lengths[len(ns)] += 1
        names.update(ns)
    assert ok / n >= 0.99, (init, ok)
    assert len(lengths) >= 3  # sampled subsets diversify trajectory length


def test_expert_emits_switch_then_permutation_on_a_coarse_rotation():
    tgt = PoseState(center=[0, 0, 1], rotation=np.eye(3), size=[0.3, 0.2, 0.1])
    x0 = PoseState(center=[0, 0, 1], rotation=Rotation.from_euler("x", 90, degrees=True).as_matrix() @ Rotation.from_euler("z", 3, degrees=True).as_matrix(), size=[0.3, 0.1, 0.2])
    pol = ExpertPolicy(seed=0)
    assert pol.act(x0, tgt, 12) == "<switch_obs>permute_axis</switch_obs>"
    perm = parse_action(pol.act(x0, tgt, 11))
    assert perm.name == "permute_axis"
    x1 = apply_action(x0, perm)
    assert rotation_error_deg(x1.rotation, tgt.rotation) < 5.0
    # no permutation for a small residual
    assert "switch_obs" not in ExpertPolicy(seed=0).act(x1, tgt, 10)


def test_expert_stops_only_when_no_dimension_is_active():
    tgt = PoseState(center=[0, 0, 0], rotation=np.eye(3), size=[1, 1, 1])
    almost = PoseState(center=[PRECISION * 0.9, 0, 0], rotation=np.eye(3), size=[1, 1, 1])
    assert ExpertPolicy().act(almost, tgt, 5) == "<stop>{}</stop>"
    off = PoseState(center=[PRECISION * 1.1, 0, 0], rotation=np.eye(3), size=[1, 1, 1])
    assert parse_action(ExpertPolicy().act(off, tgt, 5)).translate == {"x": -0.01}  # moves back by 0.01 sizes


def test_symmetric_target_nearest_to_current_pose():
    rz = lambda d: Rotation.from_euler("z", d, degrees=True).as_matrix()  # noqa: E731
    tgt = PoseState(center=[0, 0, 0], rotation=np.eye(3), size=[0.1, 0.1, 0.3])
    cur = PoseState(center=[0, 0, 0], rotation=rz(130), size=[0.1, 0.1, 0.3])
    # a continuous axis: only spins that keep the box count (90° steps here: the x and y extents are equal)
    cont = {"type": "continuous", "axis": [0, 0, 1]}
    t_cont = nearest_symmetric_target(cur, tgt, cont)
    assert rotation_error_deg(cur.rotation, t_cont.rotation) == pytest.approx(40.0, abs=1e-6)
    assert box_giou_3d(t_cont, tgt) == pytest.approx(1.0)
    flat = PoseState(center=[0, 0, 0], rotation=np.eye(3), size=[0.1, 0.2, 0.3])  # unequal extents: 180° steps
    t_flat = nearest_symmetric_target(PoseState(center=[0, 0, 0], rotation=rz(130), size=flat.size), flat, cont)
    assert rotation_error_deg(rz(130), t_flat.rotation) == pytest.approx(50.0, abs=1e-6)
    t_disc = nearest_symmetric_target(cur, tgt, {"type": "discrete", "rotations": [rz(180)]})
    assert rotation_error_deg(cur.rotation, t_disc.rotation) == pytest.approx(50.0, abs=1e-6)
    # a discrete element that does not keep the box (120° about z) is ignored
    t_tri = nearest_symmetric_target(cur, tgt, {"type": "discrete", "rotations": [rz(120), rz(240)]})
    assert np.allclose(t_tri.rotation, np.eye(3))
    # the expert rotates by the 40° to the nearest box-preserving copy, then stops with a full-GIoU box
    x, names, _, stopped = run(ExpertPolicy(seed=0), cur, tgt, symmetry=cont)
    assert stopped and box_giou_3d(x, tgt) > 0.97 and rotation_error_deg(x.rotation, tgt.rotation, cont) < 0.05


@pytest.mark.parametrize("kind", UPDATE_ERRORS)
def test_corruptions_change_the_action(kind):
    clean = UpdatePose(rotate={"z": 10.0, "x": -4.0}, translate={"x": 0.2})
    bad = corrupt_update(clean, kind, np.random.default_rng(0))
    assert bad != clean


def test_injection_keeps_only_recoverable_errors_and_spreads_kinds():
    rng = np.random.default_rng(5)
    kinds, ok, n_inj, n = collections.Counter(), 0, [], 300
    for i in range(n):
        tgt = random_target(rng, 10_000 + i)
        x0 = make_initial_pose("random", tgt, rng)
        pol = InjectingExpert(seed=i)
        x, names, injected, stopped = run(pol, x0, tgt)
        ok += stopped and success(x, tgt)
        n_inj.append(sum(injected))
        kinds.update(pol.kind_counts)
        assert not injected[-1]  # the final (stop) turn is never injected
    assert ok / n >= 0.99
    assert np.mean(n_inj) > 0.8 and max(n_inj) <= 3
    assert all(kinds[k] > 0 for k in UPDATE_ERRORS + PERMUTATION_ERRORS), kinds


def test_simulate_expert_detects_an_unrecoverable_budget():
    tgt = PoseState(center=[0, 0, 0], rotation=np.eye(3), size=[1, 1, 1])
    far = PoseState(center=[0.3, 0.1, 0], rotation=Rotation.from_euler("y", 40, degrees=True).as_matrix(), size=[1.2, 1, 1])
    assert simulate_expert(far, tgt, 6, None, seed=0)[0]
    assert not simulate_expert(far, tgt, 1, None, seed=0)[0]

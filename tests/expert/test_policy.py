"""The privileged expert and DART injection on the pose alone (no rendering): fast, many episodes."""

import collections
import zlib

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from expert.inject import PERMUTATION_ERRORS, UPDATE_ERRORS, InjectingExpert, InjectionConfig, corrupt_update, simulate_expert
from expert.policy import PRECISION, ExpertPolicy, active_dimensions, nearest_symmetric_target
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
    rng = np.random.default_rng(zlib.crc32(init.encode()))  # fixed per initializer (hash() varies per process)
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


def test_active_dimensions_are_the_residuals_that_do_not_print_as_zero():
    res = {"rotate": {"z": 0.0049, "x": -0.005, "y": 12.0}, "translate": {"x": -0.0049, "y": -0.3, "z": 0.0},
           "scale": {"x": 0.005, "y": 0.0, "z": -0.0051}}
    assert active_dimensions(res) == [("rotate", "x", -0.005), ("rotate", "y", 12.0), ("translate", "y", -0.3),
                                      ("scale", "x", 0.005), ("scale", "z", -0.0051)]
    assert active_dimensions({"rotate": {"z": 0.0049}, "translate": {}, "scale": {"x": -0.0049}}) == []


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


def _fields(a):
    return {f: dict(getattr(a, f) or {}) for f in ("rotate", "translate", "scale")}


@pytest.mark.parametrize("kind", UPDATE_ERRORS)
def test_corruptions_change_the_action_as_named(kind):
    clean = UpdatePose(rotate={"z": 10.0, "x": -4.0, "y": 3.0}, translate={"x": 0.2})
    c = _fields(clean)
    for seed in range(20):
        b = _fields(corrupt_update(clean, kind, np.random.default_rng(seed)))
        if kind in ("under_correction", "overshoot"):  # every value scaled by its own factor in the range
            lo, hi = (0.2, 0.7) if kind == "under_correction" else (1.4, 2.2)
            assert {f: set(d) for f, d in b.items()} == {f: set(d) for f, d in c.items()}
            assert all(lo <= b[f][k] / v <= hi for f, d in c.items() for k, v in d.items())
        elif kind == "sign_flip":  # exactly one value negated
            flips = [(f, k) for f, d in c.items() for k, v in d.items() if b[f][k] == -v]
            keeps = [(f, k) for f, d in c.items() for k, v in d.items() if b[f][k] == v]
            assert len(flips) == 1 and len(keeps) == 3 and {f: set(d) for f, d in b.items()} == {f: set(d) for f, d in c.items()}
        elif kind == "wrong_axis":  # one value moved to another axis of the same field
            changed = [f for f in c if b[f] != c[f]]
            assert len(changed) == 1
            f = changed[0]
            assert set(b[f]) != set(c[f]) and sum(b[f].values()) == pytest.approx(sum(c[f].values()))
        else:  # swapped_fields: translate and scale trade places
            assert b == {"rotate": c["rotate"], "translate": {}, "scale": c["translate"]}
    if kind == "swapped_fields":
        both = UpdatePose(rotate={"z": 4.0}, translate={"x": 0.2}, scale={"y": -0.1})
        assert corrupt_update(both, kind, np.random.default_rng(0)) == UpdatePose(rotate={"z": 4.0}, translate={"y": -0.1}, scale={"x": 0.2})
        # a pure rotation's angles / 90 land in the translation
        rot = UpdatePose(rotate={"z": 90.0, "x": -45.0})
        assert corrupt_update(rot, kind, np.random.default_rng(0)) == UpdatePose(translate={"x": 1.0, "y": -0.5})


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
    # two turns suffice (one full update with 2 turns left, then stop); one does not
    ok, final, turns = simulate_expert(far, tgt, 2, None, seed=0)
    assert ok and turns == 2 and success(final, tgt)
    ok, final, turns = simulate_expert(far, tgt, 1, None, seed=0)
    assert not ok and turns == 1 and not success(final, far) and success(final, tgt)


# A pose a single update_pose can fix (no permutation needed): the gate decides alone when
# min_turns_left = 1 and every eligible turn tries an injection.
GATE_TARGET = PoseState(center=[0, 0, 1], rotation=np.eye(3), size=[0.3, 0.2, 0.1])
GATE_START = PoseState(center=[0.05, -0.02, 1.03], rotation=Rotation.from_euler("zxy", [20, -8, 12], degrees=True).as_matrix(),
                       size=[0.33, 0.18, 0.1])
GATE_CONFIG = InjectionConfig(prob=1.0, min_turns_left=1)


def test_injection_gate_drops_errors_the_budget_cannot_repair():
    # 2 turns left: after an injected turn only 1 is left, and the clean expert needs an update and a
    # stop: no candidate is recoverable, so every seed acts clean (a clean full correction)
    for seed in range(20):
        pol = InjectingExpert(seed=seed, config=GATE_CONFIG)
        text, injected, log = pol.act(GATE_START, GATE_TARGET, 2)
        assert not injected and log is None and pol.n_injected == 0
        assert success(apply_action(GATE_START, parse_action(text)), GATE_TARGET)


def test_injection_gate_keeps_errors_the_budget_can_repair():
    # 3 turns left: injected error, full correction, stop fits; every seed injects and recovers in budget
    kinds = set()
    for seed in range(20):
        pol = InjectingExpert(seed=seed, config=GATE_CONFIG)
        x, names, injected, stopped = run(pol, GATE_START, GATE_TARGET, max_turns=3)
        assert injected == [True, False, False] and names == ["update_pose", "update_pose", "stop"]
        assert stopped and success(x, GATE_TARGET)
        kinds.update(k for k, n in pol.kind_counts.items() if n)
    assert kinds == set(UPDATE_ERRORS)

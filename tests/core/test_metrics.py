"""Metrics against independent references: scipy HalfspaceIntersection, Monte Carlo, brute force."""

import numpy as np
import pytest
from scipy.optimize import linprog
from scipy.spatial import ConvexHull, HalfspaceIntersection
from scipy.spatial.transform import Rotation

from gizmo_gym import metrics as M
from gizmo_gym.pose import PoseState, box_corners

RNG = np.random.default_rng(7)


def rand_box(rng, thin=False):
    s = rng.uniform(0.05, 2.0, 3)
    if thin:
        s[rng.integers(3)] *= 1e-3
    return PoseState(center=rng.normal(0, 0.4, 3), rotation=Rotation.random(random_state=int(rng.integers(2**31))).as_matrix(), size=s)


def halfspaces_ref(box):
    """Independent half-space form from the corners: each face plane through three corners."""
    c = box_corners(box)
    hull = ConvexHull(c)
    return hull.equations  # rows [n, off]: the box is {x : n·x + off <= 0}


def inter_volume_ref(a, b):
    eq = np.vstack([halfspaces_ref(a), halfspaces_ref(b)])
    A, off = eq[:, :3], eq[:, 3]
    norm = np.linalg.norm(A, axis=1)
    res = linprog(np.r_[0, 0, 0, -1], A_ub=np.c_[A, norm], b_ub=-off, bounds=[(None, None)] * 3 + [(0, None)])
    if res.x is None or res.x[3] < 1e-10:
        return 0.0
    hs = HalfspaceIntersection(eq, res.x[:3])
    return ConvexHull(hs.intersections).volume


def test_iou_matches_halfspace_intersection_on_random_boxes():
    worst = 0.0
    for i in range(400):
        a = rand_box(RNG, thin=i % 5 == 0)
        if i % 3 == 0:  # overlapping, near-identical pairs
            b = PoseState(center=a.center + RNG.normal(0, 0.05, 3), rotation=a.rotation @ Rotation.from_rotvec(RNG.normal(0, 0.2, 3)).as_matrix(), size=a.size * RNG.uniform(0.7, 1.3, 3))
        else:
            b = rand_box(RNG, thin=i % 7 == 0)
        inter = M._intersection_volume(a, b)
        ref = inter_volume_ref(a, b)
        worst = max(worst, abs(inter - ref) / min(M.box_volume(a), M.box_volume(b)))
        assert 0.0 <= M.box_iou_3d(a, b) <= 1.0
    assert worst < 1e-6, worst


def test_iou_matches_monte_carlo():
    for _ in range(5):
        a = rand_box(RNG)
        b = PoseState(center=a.center + RNG.normal(0, 0.2, 3), rotation=Rotation.random(random_state=int(RNG.integers(2**31))).as_matrix(), size=a.size)
        n = 400_000
        pts = a.center + ((RNG.random((n, 3)) - 0.5) * a.size) @ a.rotation.T
        local_b = (pts - b.center) @ b.rotation / b.size
        frac = (np.abs(local_b) <= 0.5).all(axis=1).mean()
        inter = frac * M.box_volume(a)
        se = np.sqrt(frac * (1 - frac) / n) * M.box_volume(a)
        assert abs(M._intersection_volume(a, b) - inter) < 5 * se + 1e-12


I = np.eye(3)


@pytest.mark.parametrize(
    "b,expected",
    [
        ((np.zeros(3), I, np.ones(3)), 1.0),  # identical
        ((np.array([0.5, 0, 0]), I, np.ones(3)), 0.5 / 1.5),  # half overlap
        ((np.array([1.0, 0, 0]), I, np.ones(3)), 0.0),  # touching faces
        ((np.array([3.0, 0, 0]), I, np.ones(3)), 0.0),  # disjoint
        ((np.zeros(3), I, np.full(3, 0.5)), 0.125),  # nested
        ((np.array([0.25, 0.25, 0.25]), I, np.full(3, 0.5)), 0.125),  # nested, touching a corner
        ((np.zeros(3), Rotation.from_euler("z", 90, degrees=True).as_matrix(), np.ones(3)), 1.0),  # same box, rotated frame
        ((np.zeros(3), I, np.array([1.0, 1.0, 1e-6])), 1e-6),  # thin slab inside
    ],
)
def test_iou_hand_cases(b, expected):
    a = (np.zeros(3), I, np.ones(3))
    assert M.box_iou_3d(a, b) == pytest.approx(expected, abs=1e-12)
    assert M.box_iou_3d(b, a) == pytest.approx(expected, abs=1e-12)


def test_iou_of_45_degree_rotated_square_prism():
    a = (np.zeros(3), I, np.ones(3))
    b = (np.zeros(3), Rotation.from_euler("z", 45, degrees=True).as_matrix(), np.ones(3))
    inter = 2 * (np.sqrt(2) - 1)  # regular octagon of side sqrt(2)-1 inscribed in the unit square, height 1
    assert M.box_iou_3d(a, b) == pytest.approx(inter / (2 - inter), abs=1e-12)


def test_giou_cases():
    a = (np.zeros(3), I, np.ones(3))
    assert M.box_giou_3d(a, a) == pytest.approx(1.0, abs=1e-12)
    # disjoint along x, gap 1: hull = 1 x 1 x 3, union 2 -> giou = 0 - (3 - 2) / 3
    assert M.box_giou_3d(a, (np.array([2.0, 0, 0]), I, np.ones(3))) == pytest.approx(-1 / 3, abs=1e-12)
    for _ in range(200):
        x, y = rand_box(RNG), rand_box(RNG)
        g, iou = M.box_giou_3d(x, y), M.box_iou_3d(x, y)
        assert -1.0 < g <= iou + 1e-12
        if iou == 0.0:
            assert g < 0


def test_add_sb_against_brute_force():
    a = RNG.normal(size=(700, 3))
    b = RNG.normal(size=(500, 3)) + 0.1
    d = np.linalg.norm(a[:, None] - b[None], axis=-1)
    ref = 0.5 * (d.min(1).mean() + d.min(0).mean())
    assert M.add_sb(a, b) == pytest.approx(ref, rel=1e-12)
    assert M.add_sb(a, a) == 0.0
    assert M.add_sb_success(0.009, 1.0, 0.01) and not M.add_sb_success(0.01, 1.0, 0.01)


def test_diameter_against_brute_force():
    for pts in (RNG.normal(size=(800, 3)), np.c_[RNG.normal(size=(300, 2)), np.zeros(300)], np.array([[0, 0, 0], [1, 1, 1.0]])):
        d = np.linalg.norm(pts[:, None] - pts[None], axis=-1).max()
        assert M.diameter(pts) == pytest.approx(d, rel=1e-12)


def test_rotation_error():
    for _ in range(500):
        r1 = Rotation.random(random_state=int(RNG.integers(2**31)))
        r2 = Rotation.random(random_state=int(RNG.integers(2**31)))
        ref = np.degrees((r1.inv() * r2).magnitude())
        assert M.rotation_error_deg(r1.as_matrix(), r2.as_matrix()) == pytest.approx(ref, abs=1e-9)
    tiny = Rotation.from_rotvec([1e-9, 0, 0]).as_matrix()
    assert M.rotation_error_deg(I, tiny) == pytest.approx(np.degrees(1e-9), rel=1e-6)
    flip = Rotation.from_euler("x", 180, degrees=True).as_matrix()
    assert M.rotation_error_deg(I, flip) == pytest.approx(180.0)


def test_rotation_error_with_symmetry():
    rz = lambda d: Rotation.from_euler("z", d, degrees=True).as_matrix()  # noqa: E731
    sym4 = {"type": "discrete", "rotations": [rz(90), rz(180), rz(270)]}
    g = Rotation.random(random_state=3).as_matrix()
    assert M.rotation_error_deg(g @ rz(93), g, sym4) == pytest.approx(3.0, abs=1e-9)
    cont = {"type": "continuous", "axis": [0, 0, 1]}
    # any spin about the local axis is free; a tilt of the axis by 7 degrees is not
    tilt = Rotation.from_euler("x", 7, degrees=True).as_matrix()
    assert M.rotation_error_deg(g @ rz(123), g, cont) == pytest.approx(0.0, abs=1e-7)
    assert M.rotation_error_deg(g @ rz(40) @ tilt, g, cont) == pytest.approx(7.0, abs=1e-9)
    # the closed form equals a brute-force minimum over sampled spins
    pred = Rotation.random(random_state=5).as_matrix()
    brute = min(M.rotation_error_deg(pred, g @ rz(a)) for a in np.linspace(0, 360, 36001))
    assert M.rotation_error_deg(pred, g, cont) == pytest.approx(brute, abs=1e-3)


def test_chamfer_and_fscore_toys():
    a = np.array([[0.0, 0, 0], [1, 0, 0]])
    b = np.array([[0.0, 0, 0.1], [1, 0, 0.3], [5, 0, 0]])
    # a->b: 0.1², 0.3² ; b->a: 0.1², 0.3², 4²
    assert M.chamfer_squared(a, b) == pytest.approx((0.01 + 0.09) / 2 + (0.01 + 0.09 + 16) / 3)
    # threshold 0.2: precision 1/2, recall 1/3
    assert M.f_score(a, b, 0.2) == pytest.approx(2 * 0.5 * (1 / 3) / (0.5 + 1 / 3))
    assert M.f_score(a, a + 10, 0.1) == 0.0


def test_aabb_iou():
    assert M.aabb_iou([[0, 0, 0], [2, 1, 1]], [[1, 0, 0], [3, 1, 1]]) == pytest.approx(1 / 3)
    assert M.aabb_iou([[0, 0, 0], [1, 1, 1]], [[2, 2, 2], [3, 3, 3]]) == 0.0


def test_average_precision_hand_computed():
    gt = [(np.zeros(3), I, np.ones(3)), (np.array([5.0, 0, 0]), I, np.ones(3))]
    preds = [
        (np.array([0.05, 0, 0]), I, np.ones(3)),  # matches gt0, IoU 0.905
        (np.array([9.0, 0, 0]), I, np.ones(3)),  # false positive
        (np.array([5.6, 0, 0]), I, np.ones(3)),  # gt1 at IoU 0.4/1.6 = 0.25
    ]
    out = M.average_precision_3d(preds, [0.9, 0.8, 0.7], gt)
    # thresholds <= 0.25: ranks TP, FP, TP -> precision 1, 1/2, 2/3 at recall 1/2, 1/2, 1
    #   envelope: recall 0.5 at precision 1, recall 1 at 2/3 -> AP = 0.5 + 0.5 * 2/3
    # thresholds > 0.25 (0.30 .. 0.50): only gt0 found -> AP = 0.5
    ap_low, ap_high = 0.5 + 0.5 * 2 / 3, 0.5
    assert set(out["ap"]) == set(M.AP_IOU_THRESHOLDS) and 0.15 in out["ap"]
    for t, v in out["ap"].items():
        assert v == pytest.approx(ap_low if t <= 0.25 else ap_high)
    assert out["map"] == pytest.approx((5 * ap_low + 5 * ap_high) / 10)
    assert np.isnan(M.average_precision_3d(preds, [1, 1, 1], [])["map"])
    assert M.average_precision_3d([], [], gt)["map"] == 0.0


def test_box_symmetries_keep_the_box():
    rz = lambda d: Rotation.from_euler("z", d, degrees=True).as_matrix()  # noqa: E731
    square = [0.1, 0.1, 0.3]
    assert len(M.box_symmetries(None, square)) == 1
    cont = M.box_symmetries({"type": "continuous", "axis": [0, 0, 1]}, square)
    assert len(cont) == 4 and any(np.allclose(r, rz(90)) for r in cont)
    assert len(M.box_symmetries({"type": "continuous", "axis": [0, 0, 1]}, [0.1, 0.2, 0.3])) == 2  # 180° only
    tri = M.box_symmetries({"type": "discrete", "rotations": [rz(120), rz(240)]}, square)
    assert len(tri) == 1  # a 120° turn does not map the box onto itself
    for r in cont:
        b = PoseState(center=np.zeros(3), rotation=r, size=square)
        assert M.box_iou_3d(b, (np.zeros(3), I, np.array(square))) == pytest.approx(1.0)

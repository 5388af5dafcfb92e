"""Eq. 5 and Eq. 6 against independent scipy computations on thousands of random states."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gizmo_gym import pose as P
from gizmo_gym.errors import PoseError

RNG = np.random.default_rng(1234)
N = 3000


def random_state(rng):
    return P.PoseState(
        center=rng.normal(0, 2, 3),
        rotation=Rotation.random(random_state=int(rng.integers(2**31))).as_matrix(),
        size=rng.uniform(0.02, 3.0, 3),
    )


def test_euler_matches_scipy_intrinsic_zxy():
    ang = RNG.uniform(-180, 180, (N, 3))
    ref = Rotation.from_euler("ZXY", ang, degrees=True).as_matrix()
    ours = np.stack([P.euler_zxy_matrix(*a) for a in ang])
    assert np.abs(ours - ref).max() < 1e-12


def test_update_pose_matches_independent_eq5():
    worst = 0.0
    for _ in range(N):
        st = random_state(RNG)
        dr = RNG.uniform(-180, 180, 3)
        dp = RNG.uniform(-2, 2, 3)
        ds = RNG.uniform(-0.5, 2.0, 3)
        out = P.apply_update_pose(
            st, rotate=dict(zip("zxy", dr)), translate=dict(zip("xyz", dp)), scale=dict(zip("xyz", ds))
        )
        # independent: scipy composes the local rotation, then p' = p + R' (dp * s)
        r_ref = (Rotation.from_matrix(st.rotation) * Rotation.from_euler("ZXY", dr, degrees=True)).as_matrix()
        s_ref = st.size * (1 + ds)
        p_ref = st.center + r_ref @ (dp * st.size)
        worst = max(worst, np.abs(out.rotation - r_ref).max(), np.abs(out.center - p_ref).max(), np.abs(out.size - s_ref).max())
    assert worst < 1e-9


def test_missing_fields_and_keys_are_zero():
    st = random_state(RNG)
    assert P.apply_update_pose(st).allclose(st, atol=1e-12)
    a = P.apply_update_pose(st, rotate={"x": 10.0})
    b = P.apply_update_pose(st, rotate={"z": 0.0, "x": 10.0, "y": 0.0}, translate={}, scale=None)
    assert a.allclose(b, atol=1e-12)


def test_translation_uses_rotated_frame_and_old_size():
    st = P.PoseState(center=[0, 0, 0], rotation=np.eye(3), size=[2.0, 1.0, 1.0])
    out = P.apply_update_pose(st, rotate={"z": 90}, translate={"x": 1.0}, scale={"x": 1.0})
    # the new local x is world +y; the step is 1 x the OLD x-size (2 m), the size doubles afterwards
    assert np.allclose(out.center, [0, 2, 0], atol=1e-12)
    assert np.allclose(out.size, [4, 1, 1])


def test_update_bounds_are_rejected_not_clipped():
    st = random_state(RNG)
    for kw in ({"rotate": {"z": 180.01}}, {"translate": {"y": -10.5}}, {"scale": {"x": -0.95}}, {"scale": {"z": 9.5}}, {"rotate": {"x": float("nan")}}):
        with pytest.raises(PoseError):
            P.apply_update_pose(st, **kw)
    tiny = P.PoseState(center=[0, 0, 0], rotation=np.eye(3), size=[0.0015, 1, 1])
    with pytest.raises(PoseError, match="outside"):
        P.apply_update_pose(tiny, scale={"x": -0.5})


def test_rotation_stays_orthonormal_over_long_chains():
    st = random_state(RNG)
    for _ in range(5000):
        st = P.apply_update_pose(st, rotate=dict(zip("zxy", RNG.uniform(-180, 180, 3))))
    assert np.abs(st.rotation.T @ st.rotation - np.eye(3)).max() < 1e-12
    assert abs(np.linalg.det(st.rotation) - 1) < 1e-12


def test_24_permutations_are_distinct_proper_rotations_covering_the_cube_group():
    perms = P.AXIS_PERMUTATIONS
    assert len(perms) == 24 and len(set(perms)) == 24
    mats = [P.permutation_matrix(x, z) for x, z in perms]
    for m in mats:
        assert np.allclose(m.T @ m, np.eye(3)) and np.isclose(np.linalg.det(m), 1)
        assert set(np.abs(m).ravel()) == {0.0, 1.0}
    keys = {tuple(m.astype(int).ravel()) for m in mats}
    assert len(keys) == 24
    # the rotation group of the cube, generated independently: all signed permutation matrices with det +1
    import itertools

    cube = set()
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((-1, 1), repeat=3):
            m = np.zeros((3, 3), int)
            for i, j in enumerate(perm):
                m[i, j] = signs[i]
            if round(np.linalg.det(m)) == 1:
                cube.add(tuple(m.ravel()))
    assert keys == cube


def test_permute_axis_matches_eq6_columns():
    for x, z in P.AXIS_PERMUTATIONS:
        st = random_state(RNG)
        out = P.apply_permute_axis(st, x, z)
        ex, ez = P.AXIS_VECTORS[x], P.AXIS_VECTORS[z]
        # new local x / z axes in world are the old frame's signed axes
        assert np.allclose(out.rotation[:, 0], st.rotation @ ex)
        assert np.allclose(out.rotation[:, 2], st.rotation @ ez)
        assert np.allclose(out.rotation[:, 1], np.cross(out.rotation[:, 2], out.rotation[:, 0]))
        assert np.array_equal(out.size, st.size) and np.array_equal(out.center, st.center)


@pytest.mark.parametrize("x,z", [("x", "x"), ("x", "-x"), ("y", "-y"), ("w", "x"), ("+x", "z"), ("x", ""), (None, "z")])
def test_invalid_permutations_rejected(x, z):
    with pytest.raises(PoseError):
        P.permutation_matrix(x, z)


def test_box_corners_order_and_geometry():
    st = random_state(RNG)
    c = P.box_corners(st)
    assert c.shape == (8, 3)
    local = (c - st.center) @ st.rotation / st.size  # back to the unit box
    assert np.allclose(np.abs(local), 0.5)
    for i in range(8):
        signs = np.sign(local[i])
        assert i == 4 * (signs[0] > 0) + 2 * (signs[1] > 0) + (signs[2] > 0)
    assert len(P.BOX_EDGES) == 12
    lengths = sorted(np.linalg.norm(c[i] - c[j]) for i, j in P.BOX_EDGES)
    assert np.allclose(lengths, sorted(np.repeat(st.size, 4)))


def test_solve_update_pose_is_the_inverse_of_eq5():
    checked = 0
    for _ in range(500):
        st, tgt = random_state(RNG), random_state(RNG)
        rot, trans, scale = P.solve_update_pose(st, tgt)
        if max(abs(v) for v in trans.values()) > P.TRANSLATE_BOUND or not P.SCALE_DELTA_MIN <= min(scale.values()) <= max(scale.values()) <= P.SCALE_DELTA_MAX:
            continue
        out = P.apply_update_pose(st, rot, trans, scale)
        assert out.allclose(tgt, atol=1e-9)
        checked += 1
    assert checked >= 150  # about 60% of the random pairs are reachable in one update; the skip cannot hide all


def test_pose_state_validation():
    with pytest.raises(PoseError):
        P.PoseState(center=[0, 0], rotation=np.eye(3), size=[1, 1, 1])
    with pytest.raises(PoseError):
        P.PoseState(center=[0, 0, 0], rotation=np.diag([1, 1, -1]), size=[1, 1, 1])
    with pytest.raises(PoseError):
        P.PoseState(center=[0, 0, np.inf], rotation=np.eye(3), size=[1, 1, 1])
    with pytest.raises(PoseError):
        P.PoseState(center=[0, 0, 0], rotation=np.eye(3), size=[1, 0, 1])
    st = random_state(RNG)
    with pytest.raises(ValueError):
        st.center[0] = 1.0  # read-only
    assert P.PoseState.from_dict(st.to_dict()).allclose(st, atol=0)

"""Eq. 1 keyframe selection: hand-made two-frame cases, the traversal rule, coverage, uniform baseline."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from upstream import keyframes as kf
from upstream.errors import CaptureError
from gizmo_gym.errors import TaskError

H = W = 8
F = 8.0
K = np.array([[F, 0.0, 3.5], [0.0, F, 3.5], [0.0, 0.0, 1.0]])
REALDATA = Path(__file__).resolve().parents[2] / ".." / "shared" / "realdata" / "7scenes"


def wall(z=2.0):
    return np.full((H, W), z, dtype=np.float64)


def pose(tx=0.0, ty=0.0, tz=0.0, rot=None):
    t = np.eye(4)
    if rot is not None:
        t[:3, :3] = rot
    t[:3, 3] = [tx, ty, tz]
    return t


def pair_c(d0, d1, p0, p1, delta=0.05):
    """(c_{0->1}, c_{1->0}) with every valid pixel sampled."""
    depths = np.stack([d0, d1])
    poses = np.stack([p0, p1])
    fp = kf.sample_points(depths, K, poses, n_points=H * W)
    w2c = np.linalg.inv(poses)
    c = kf.directional_covisibility(fp.points, fp.valid, depths.astype(np.float32), np.stack([K, K]), w2c, delta)
    return c[0, 1], c[1, 0]


def test_identical_frames_full_covisibility_and_temporal_weight():
    c01, c10 = pair_c(wall(), wall(), pose(), pose())
    assert c01 == 1.0 and c10 == 1.0
    s = kf.similarity(c01, c10, 1, lam=0.5, tau=10.0)
    assert s == pytest.approx(0.5 + 0.5 * math.exp(-0.1))


def test_half_invalid_target_gives_asymmetric_covisibility_and_harmonic_mean():
    d1 = wall()
    d1[:, :4] = 0.0  # left half of frame 1 has no depth
    c01, c10 = pair_c(wall(), d1, pose(), pose())
    assert c01 == 0.5  # frame-0 points on the left half hit invalid pixels of frame 1
    assert c10 == 1.0  # all 32 frame-1 points land on valid frame-0 pixels at the same depth
    assert kf.similarity(c01, c10, 0) == pytest.approx(2 * 0.5 * 1.0 / 1.5)


def test_depth_tolerance_delta_is_inclusive_band():
    inside = pair_c(wall(2.0), wall(2.04), pose(), pose(), delta=0.05)
    outside = pair_c(wall(2.0), wall(2.06), pose(), pose(), delta=0.05)
    assert inside == (1.0, 1.0)
    assert outside == (0.0, 0.0)
    # no covisibility at all: eps keeps the harmonic mean at 0 instead of 0/0
    assert kf.similarity(*outside, 0) == 0.0


def test_sideways_shift_by_half_the_image_overlaps_half():
    # Wall at 2 m, f = 8 px: one pixel spans 0.25 m; a 1 m shift moves the image by 4 of 8 columns.
    c01, c10 = pair_c(wall(), wall(), pose(), pose(tx=1.0))
    assert (c01, c10) == (0.5, 0.5)
    assert kf.similarity(c01, c10, 0) == pytest.approx(0.5)


def test_occluder_in_target_breaks_covisibility_of_those_pixels():
    d1 = wall()
    d1[2, 2] = d1[5, 6] = d1[7, 0] = 1.0  # something 1 m closer on three pixels
    c01, c10 = pair_c(wall(), d1, pose(), pose())
    assert c01 == pytest.approx(61 / 64)
    assert c10 == pytest.approx(61 / 64)


def test_camera_facing_away_sees_nothing():
    turn = np.diag([-1.0, 1.0, -1.0])  # 180 degrees about y
    c01, c10 = pair_c(wall(), wall(), pose(), pose(rot=turn))
    assert (c01, c10) == (0.0, 0.0)


def test_empty_frame_has_zero_covisibility():
    c01, c10 = pair_c(wall(), np.zeros((H, W)), pose(), pose())
    assert (c01, c10) == (0.0, 0.0)


def test_traversal_keeps_frame_below_threshold_strictly():
    depths = np.stack([wall()] * 3)
    poses = np.stack([pose()] * 3)
    # lam = 0, tau = 1: s(0, 1) = e^-1, s(0, 2) = e^-2 for identical views.
    assert kf.select_keyframes(depths, K, poses, lam=0.0, tau=1.0, threshold=0.2) == [0, 2]
    assert kf.select_keyframes(depths, K, poses, lam=0.0, tau=1.0, threshold=math.exp(-1.0)) == [0, 2]
    assert kf.select_keyframes(depths, K, poses, lam=0.0, tau=1.0, threshold=math.exp(-1.0) + 1e-12) == [0, 1, 2]
    assert kf.select_keyframes(depths, K, poses, lam=0.0, tau=1.0, threshold=math.exp(-2.0)) == [0]


def test_traversal_compares_with_every_kept_keyframe():
    # frames: A, B (disjoint from A), A again. With lam = 1 (no temporal term) frame 2 matches frame 0.
    depths = np.stack([wall(), wall(), wall()])
    poses = np.stack([pose(), pose(tx=10.0), pose()])
    assert kf.select_keyframes(depths, K, poses, lam=1.0, threshold=0.5) == [0, 1]
    # with a strong temporal decay the revisit counts as new
    assert kf.select_keyframes(depths, K, poses, lam=0.0, tau=0.5, threshold=0.5) == [0, 1, 2]


def _room_capture(n=7, seed=0):
    """A synthetic ray-cast box room (4 x 3 x 5 m) seen from cameras on a circle."""
    rng = np.random.default_rng(seed)
    h, w, f = 12, 16, 12.0
    kmat = np.array([[f, 0, 7.5], [0, f, 5.5], [0, 0, 1.0]])
    lo, hi = np.array([-2.0, -1.5, -2.5]), np.array([2.0, 1.5, 2.5])
    depths, poses = [], []
    for i in range(n):
        yaw = 0.6 * i + rng.normal(0, 0.05)
        c, s = math.cos(yaw), math.sin(yaw)
        r = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
        t = np.array([0.5 * math.sin(i), 0.1 * i - 0.3, 0.3 * math.cos(i)])
        rows, cols = np.mgrid[0:h, 0:w]
        rays = np.stack([(cols - 7.5) / f, (rows - 5.5) / f, np.ones_like(cols, float)], -1) @ r.T
        with np.errstate(divide="ignore"):
            tmax = np.max(np.stack([(hi - t) / rays, (lo - t) / rays], 0), 0)
        dist = np.min(np.where(np.isfinite(tmax) & (tmax > 0), tmax, np.inf), -1)  # ray parameter = z-depth
        d = dist.copy()
        d[rng.random(d.shape) < 0.1] = 0.0  # holes
        depths.append(d)
        poses.append(pose(*t, rot=r))
    return np.stack(depths), kmat, np.stack(poses)


def _brute_hits(depths, kmat, poses, i, j, delta):
    """Per-pixel loop: {(row, col) valid in frame i: its point is covisible with frame j}, and the valid count."""
    h, w = depths.shape[1:]
    hits, total = set(), 0
    w2c = np.linalg.inv(poses[j])
    kinv = np.linalg.inv(kmat)
    for r in range(h):
        for c in range(w):
            z = depths[i, r, c]
            if z <= 0:
                continue
            total += 1
            p_world = poses[i] @ np.append(kinv @ np.array([c, r, 1.0]) * z, 1.0)
            q = (w2c @ p_world)[:3]
            if q[2] <= 0:
                continue
            u, v = (kmat @ q)[:2] / q[2]
            cc, rr = math.floor(u + 0.5), math.floor(v + 0.5)
            if 0 <= cc < w and 0 <= rr < h and depths[j, rr, cc] > 0 and abs(q[2] - depths[j, rr, cc]) <= delta:
                hits.add((r, c))
    return hits, total


def _brute_c(depths, kmat, poses, i, j, delta):
    """Per-pixel loop version of c_{i->j} with all valid pixels of frame i."""
    hits, total = _brute_hits(depths, kmat, poses, i, j, delta)
    return len(hits) / total if total else 0.0


def test_vectorised_matrix_matches_per_pixel_loops_and_traversal_matches_matrix():
    depths, kmat, poses = _room_capture()
    n = len(depths)
    lam, tau, delta = 0.3, 2.0, 0.05
    s = kf.similarity_matrix(depths, kmat, poses, delta=delta, lam=lam, tau=tau, n_points=10_000)
    for i in range(n):
        for j in range(n):
            cij, cji = _brute_c(depths, kmat, poses, i, j, delta), _brute_c(depths, kmat, poses, j, i, delta)
            ref = (2 * cij * cji / max(cij + cji, kf.EPS)) * (lam + (1 - lam) * math.exp(-abs(i - j) / tau))
            assert s[i, j] == pytest.approx(ref, abs=1e-12)
    off = s[~np.eye(n, dtype=bool)]
    assert ((off > 0) & (off < 0.9)).sum() >= n  # the room really has partial overlaps
    for thr in (0.2, 0.4, 0.6):
        keep = [0]
        for i in range(1, n):
            if all(s[i, k] < thr for k in keep):
                keep.append(i)
        assert kf.select_keyframes(depths, kmat, poses, delta=delta, lam=lam, tau=tau, threshold=thr,
                                   n_points=10_000) == keep


def test_sampling_is_deterministic_and_bounded():
    depths, kmat, poses = _room_capture()
    a = kf.sample_points(depths, kmat, poses, n_points=50, seed=3)
    b = kf.sample_points(depths, kmat, poses, n_points=50, seed=3)
    assert a.points.shape == (len(depths), 50, 3) and a.valid.all()
    np.testing.assert_array_equal(a.points, b.points)
    # every sample is a distinct valid pixel of its own frame, back-projected: in its camera it lands on
    # an integer pixel centre at that pixel's depth (as stored: float32)
    d32 = depths.astype(np.float32).astype(np.float64)
    for i in range(len(depths)):
        q = (a.points[i] - poses[i, :3, 3]) @ poses[i, :3, :3]  # camera coordinates
        uv = (q @ kmat.T)[:, :2] / q[:, 2:]
        px = np.rint(uv).astype(int)
        np.testing.assert_allclose(uv, px, atol=1e-9)
        assert len({tuple(p) for p in px}) == 50
        np.testing.assert_allclose(q[:, 2], d32[i, px[:, 1], px[:, 0]], rtol=1e-12)
    other = kf.sample_points(depths, kmat, poses, n_points=50, seed=4)
    assert not np.array_equal(other.points, a.points)
    assert kf.select_keyframes(depths, kmat, poses, n_points=50) == kf.select_keyframes(depths, kmat, poses, n_points=50)


def test_coverage_of_shifted_pair_and_of_all_frames():
    depths = np.stack([wall(), wall()])
    poses = np.stack([pose(), pose(tx=1.0)])
    cov = kf.coverage(depths, K, poses, [0], n_points=64)
    np.testing.assert_allclose(cov.per_frame, [1.0, 0.5])
    assert cov.mean == pytest.approx(0.75) and cov.worst == pytest.approx(0.5)
    rd, rk, rp = _room_capture()
    full = kf.coverage(rd, rk, rp, range(len(rd)))
    assert full.mean == 1.0 and full.worst == 1.0
    index = kf.CoverageIndex(rd, rk, rp)
    assert index.evaluate([0]).mean < index.evaluate([0, 3]).mean <= 1.0
    # against per-pixel loops (every valid pixel is sampled: 12 x 16 < n_points): a pixel is covered when
    # it is covisible with at least one keyframe
    for keys in ([0], [0, 3], [1, 4, 6]):
        covered, totals = [], []
        for i in range(len(rd)):
            hits = set().union(*(_brute_hits(rd, rk, rp, i, k, kf.DEFAULT_DELTA_M)[0] for k in keys))
            covered.append(len(hits))
            totals.append(int((rd[i] > 0).sum()))
        got = index.evaluate(keys)
        np.testing.assert_allclose(got.per_frame, np.array(covered) / totals, rtol=0, atol=1e-12)
        assert got.mean == pytest.approx(sum(covered) / sum(totals), abs=1e-12)
        assert got.worst == pytest.approx(min(np.array(covered) / totals), abs=1e-12)


def test_uniform_keyframes():
    assert kf.uniform_keyframes(10, 4) == [0, 3, 6, 9]
    assert kf.uniform_keyframes(5, 5) == [0, 1, 2, 3, 4]
    assert kf.uniform_keyframes(7, 1) == [0]
    for bad in ((0, 1), (5, 0), (5, 6)):
        with pytest.raises(CaptureError):
            kf.uniform_keyframes(*bad)


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 500), st.data())
def test_uniform_keyframes_sorted_unique_from_zero(n, data):
    k = data.draw(st.integers(1, n))
    idx = kf.uniform_keyframes(n, k)
    assert len(idx) == k and idx[0] == 0 and idx == sorted(set(idx)) and idx[-1] <= n - 1
    if k > 1:
        assert idx[-1] == n - 1
        gaps = np.diff(idx)
        assert gaps.max() - gaps.min() <= 1  # evenly spread: gaps of floor or ceil of (n - 1) / (k - 1)


def test_bad_inputs_raise_capture_errors():
    d = np.stack([wall()] * 2)
    p = np.stack([pose()] * 2)
    with pytest.raises(CaptureError):
        kf.select_keyframes(d[0], K, p)
    with pytest.raises(CaptureError):
        kf.select_keyframes(d, np.eye(4), p)
    with pytest.raises(CaptureError):
        kf.select_keyframes(d, K, p[:1])
    bad_pose = p.copy()
    bad_pose[1, :3, :3] *= 2.0
    with pytest.raises(TaskError):  # CaptureError is a TaskError
        kf.select_keyframes(d, K, bad_pose)
    for kw in ({"lam": 1.5}, {"tau": 0.0}, {"delta": -1.0}, {"threshold": float("nan")}, {"n_points": 0}):
        with pytest.raises(CaptureError):
            kf.select_keyframes(d, K, p, **kw)
    # per-frame intrinsics are accepted, NaN depth counts as invalid
    d2 = d.copy()
    d2[1, 0, 0] = np.nan
    assert kf.select_keyframes(d2, np.stack([K, K]), p) == [0]


@pytest.mark.skipif(not REALDATA.is_dir(), reason="../shared/realdata/7scenes is absent")
def test_7scenes_keyframes_follow_the_full_matrix_and_beat_one_frame():
    """On real depth (holes, noise, tracker poses) the incremental selection keeps exactly the frames the
    traversal rule picks on the full similarity matrix. Every 5th frame: the camera comes back to places
    it has seen, so comparing with the last keyframe only would not do. Speed: ``python -m benchmarks.upstream_keyframes``."""
    from upstream.capture import load_7scenes

    cap = load_7scenes(REALDATA, step=5, max_frames=60, downsample=4)
    assert cap.depths.shape == (60, 120, 160) and cap.depths.max() < 10.0
    s = kf.similarity_matrix(cap.depths, cap.intrinsics, cap.poses)  # same defaults and sampling seed
    for thr in (0.3, kf.DEFAULT_THRESHOLD):
        keys = kf.select_keyframes(cap.depths, cap.intrinsics, cap.poses, threshold=thr)
        assert keys[0] == 0 and keys == sorted(set(keys)) and 1 < len(keys) < 60
        keep, last_only = [0], [0]
        for i in range(1, len(s)):
            if all(s[i, k] < thr for k in keep):
                keep.append(i)
            if s[i, last_only[-1]] < thr:
                last_only.append(i)
        assert keys == keep, thr
        assert keys != last_only, thr  # the revisits matter at this threshold
    index = kf.CoverageIndex(cap.depths, cap.intrinsics, cap.poses, seed=1)
    assert index.evaluate(keys).mean > index.evaluate([0]).mean


@pytest.mark.slow
@pytest.mark.skipif(not REALDATA.is_dir(), reason="../shared/realdata/7scenes is absent")
def test_7scenes_default_beats_uniform_at_equal_count():
    from upstream.capture import load_7scenes

    cap = load_7scenes(REALDATA, downsample=2)
    keys = kf.select_keyframes(cap.depths, cap.intrinsics, cap.poses)
    index = kf.CoverageIndex(cap.depths, cap.intrinsics, cap.poses, seed=1)
    geo, uni = index.evaluate(keys), index.evaluate(kf.uniform_keyframes(len(cap), len(keys)))
    assert geo.mean > uni.mean and geo.worst > uni.worst

"""Depth-noise model and fusion, on depth computed analytically (a plane in front of the camera)."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from gizmo_gym.tasks.capture import (DepthNoise, apply_depth_noise, backproject, dilate_mask, fuse_frames, intrinsics, look_at,
                                    project_points)


def _plane_depth(w=160, h=120, z=1.0, tilt_deg=0.0):
    K = intrinsics(w, h, 60.0)
    u = np.arange(w, dtype=np.float64)[None, :].repeat(h, 0)
    # plane through (0, 0, z) tilted about the camera's y axis: z(x) = z + tan(tilt) x
    t = np.tan(np.deg2rad(tilt_deg))
    xn = (u - K[0, 2]) / K[0, 0]
    depth = z / (1 - t * xn)
    return depth, K


def test_exact_depth_when_disabled():
    d, K = _plane_depth()
    out = apply_depth_noise(d, K, np.random.default_rng(0), DepthNoise(enabled=False))
    assert out.dtype == np.float32 and np.allclose(out, d, atol=1e-6)


@pytest.mark.parametrize("z", [0.6, 1.5, 3.0])
def test_axial_noise_grows_with_distance_and_is_quantised(z):
    d, K = _plane_depth(z=z)
    m = DepthNoise(dropout=0.0)
    out = apply_depth_noise(d, K, np.random.default_rng(1), m)
    valid = out > 0
    assert valid.mean() > 0.95
    err = (out - d)[valid]
    sigma = m.sigma0_m + m.sigma2 * (z - 0.4) ** 2
    # quantisation adds at most half a disparity step and half a storage step to the Gaussian part
    step = z**2 / (K[0, 0] * m.baseline_m * m.subpixel)
    assert abs(err.std() - np.sqrt(sigma**2 + step**2 / 12 + m.storage_step_m**2 / 12)) < 0.35 * sigma + 0.5 * step
    assert np.allclose(np.round(out[valid] / 0.001) * 0.001, out[valid], atol=1e-6)


def test_edges_and_grazing_angles_go_missing():
    d, K = _plane_depth(z=1.0)
    d[:, 80:] = 2.0  # a depth step at column 80
    out = apply_depth_noise(d, K, np.random.default_rng(2), DepthNoise(dropout=0.0))
    assert (out[:, 78:82] == 0).all()
    assert (out[:, 10:70] > 0).mean() > 0.97
    g, K = _plane_depth(z=1.0, tilt_deg=80.0)
    g = np.where(g > 0, g, 0)
    graz = apply_depth_noise(np.clip(g, 0, 5.9), K, np.random.default_rng(3), DepthNoise(dropout=0.0))
    flat = apply_depth_noise(_plane_depth(z=1.0)[0], K, np.random.default_rng(3), DepthNoise(dropout=0.0))
    assert (graz > 0).mean() < 0.5 * (flat > 0).mean()


def test_range_limits_and_determinism():
    d, K = _plane_depth(z=7.0)
    assert (apply_depth_noise(d, K, np.random.default_rng(0)) == 0).all()
    d, K = _plane_depth(z=1.2)
    a = apply_depth_noise(d, K, np.random.default_rng(5))
    b = apply_depth_noise(d, K, np.random.default_rng(5))
    assert a.tobytes() == b.tobytes()


def test_backproject_inverts_projection_and_fusion_merges_views():
    rng = np.random.default_rng(0)
    K = intrinsics(64, 48, 60.0)
    c2w = look_at([0.3, -1.0, 0.8], [0, 0, 0])
    depth = rng.uniform(0.5, 2.0, (48, 64)).astype(np.float32)
    pts, idx = backproject(depth, K, c2w)
    uv, z = project_points(pts, K, c2w)
    assert np.allclose(uv[:, 0], idx % 64, atol=1e-6) and np.allclose(uv[:, 1], idx // 64, atol=1e-6)
    assert np.allclose(z, depth.reshape(-1)[idx], atol=1e-5)
    rgb = rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)
    p1, c1 = fuse_frames([depth, depth], [rgb, rgb], [K, K], [c2w, c2w], voxel_m=0.0, max_points=10**6)
    assert len(p1) == 2 * depth.size
    # no voxel grid: both views' points, in order, with their pixels' colours
    np.testing.assert_allclose(p1, np.concatenate([pts, pts]), atol=1e-6)
    np.testing.assert_array_equal(c1, np.concatenate([rgb.reshape(-1, 3)[idx]] * 2))
    # a 10 cm grid: one point per occupied voxel at the mean of its points (and colours), computed by a loop
    groups = {}
    for q, c in zip(np.concatenate([pts, pts]), np.concatenate([rgb.reshape(-1, 3)[idx]] * 2)):
        groups.setdefault(tuple(np.floor(q / 0.1).astype(int)), []).append((q, c))
    ref_p = np.array([np.mean([q for q, _ in v], 0) for v in groups.values()])
    ref_c = np.array([np.round(np.mean([c for _, c in v], 0)) for v in groups.values()])
    pv, cv = fuse_frames([depth, depth], [rgb, rgb], [K, K], [c2w, c2w], voxel_m=0.1, max_points=10**6)
    assert len(pv) == len(ref_p) < 0.6 * depth.size  # distinct pixels do share voxels
    d, j = cKDTree(ref_p).query(pv)
    assert d.max() < 1e-6 and len(set(j)) == len(ref_p)  # one fused point per voxel mean
    np.testing.assert_array_equal(cv, ref_c[j])
    # over the cap: distinct points of the uncapped cloud
    full, _ = fuse_frames([depth, depth], [rgb, rgb], [K, K], [c2w, c2w], voxel_m=0.01, max_points=10**6)
    p2, _ = fuse_frames([depth, depth], [rgb, rgb], [K, K], [c2w, c2w], voxel_m=0.01, max_points=1000)
    assert len(p2) == 1000 and p2.dtype == np.float32 and len(full) > 1000
    assert len(np.unique(p2, axis=0)) == 1000 and set(map(tuple, p2)) <= set(map(tuple, full))


def test_dilate_mask_grows_by_4_neighbour_steps():
    m = np.zeros((9, 9), dtype=bool)
    m[4, 4] = True
    m[0, 8] = True  # at the border: grows inside the image only
    one, two = dilate_mask(m, 1), dilate_mask(m, 2)
    assert one.sum() == 5 + 3 and two.sum() == 13 + 6  # a plus, then a diamond (|dy| + |dx| <= r)
    yy, xx = np.mgrid[:9, :9]
    assert (two == ((np.abs(yy - 4) + np.abs(xx - 4) <= 2) | (yy + np.abs(xx - 8) <= 2))).all()
    same = dilate_mask(m, 0)
    assert (same == m).all() and same is not m and m.sum() == 2  # a copy; the input is untouched

"""The scene simulator: render -> depth noise -> fusion along given poses, in that order, from one rng."""

import numpy as np
import pytest

from gizmo_gym.render import Camera, render_rgbd
from gizmo_gym.tasks.capture import (DepthNoise, apply_depth_noise, backproject, fuse_frames, intrinsics, look_at,
                                    orbit_trajectory)
from gizmo_gym.tasks.scenes import build_layout
from gizmo_gym.tasks.simulate import CAMERA_FAR_M, CAMERA_NEAR_M, layout_meshes, simulate_capture

W, H = 64, 48
POOL = ["003_cracker_box", "005_tomato_soup_can", "025_mug", "061_foam_brick"]


@pytest.fixture(scope="module")
def scene():
    rng = np.random.default_rng([6, 0])  # a layout whose 4 frames all show objects
    layout = build_layout("room", rng, POOL, 3, dup_prob=0.0)
    K = intrinsics(W, H, 62.0)
    poses = orbit_trajectory(layout.focus, layout.radius, layout.elevation_deg, 4, rng, arc_deg=layout.arc_deg)
    sim = simulate_capture(layout, K, poses, W, H, np.random.default_rng(5), voxel_m=0.01, max_points=1500)
    return layout, K, poses, sim


def test_frames_are_the_render_with_noisy_depth_and_one_rng_in_order(scene):
    """Per frame: render, then the noise model from the shared rng; the fusion draws from the same rng after."""
    layout, K, poses, sim = scene
    rng = np.random.default_rng(5)
    meshes = layout_meshes(layout)
    depths, rgbs = [], []
    for f, c2w in enumerate(poses):
        rgb, depth, ids = render_rgbd(meshes, Camera(K, c2w, W, H, near=CAMERA_NEAR_M, far=CAMERA_FAR_M),
                                      light_dir=layout.light_dir, ambient=layout.ambient)
        noisy = apply_depth_noise(depth, K, rng, DepthNoise())
        assert sim.rgbs[f].tobytes() == rgb.tobytes() and sim.ids[f].tobytes() == ids.tobytes()
        assert sim.depths[f].tobytes() == noisy.tobytes()
        hit = (ids >= 0) & (ids < len(layout.objects)) & (noisy > 0)  # on the objects, under a metre away
        err = np.abs(noisy[hit] - depth[hit])
        assert 0 < np.median(err) < 0.01 and (noisy[depth > 0] == 0).any()  # mm-scale noise and holes
        depths.append(noisy)
        rgbs.append(rgb)
    pts, cols = fuse_frames(depths, rgbs, [K] * 4, poses, voxel_m=0.01, max_points=1500, rng=rng)
    assert sim.points.tobytes() == pts.tobytes() and sim.colors.tobytes() == cols.tobytes()
    assert len(sim.points) == 1500  # capped


def test_object_ids_come_first_and_visible_counts_their_pixels(scene):
    layout, K, poses, sim = scene
    n = len(layout.objects)
    assert sim.visible.shape == (4, n)
    for f, ids in enumerate(sim.ids):
        assert [int((ids == k).sum()) for k in range(n)] == sim.visible[f].tolist()
    for k, obj in enumerate(layout.objects):  # id k is object k: its pixels lie in object k's box
        pts = np.concatenate([backproject(d, K, c2w, ids == k)[0] for d, c2w, ids in zip(sim.depths, poses, sim.ids)])
        local = np.abs((pts - obj.pose.center) @ obj.pose.rotation) / obj.pose.size
        assert len(pts) >= 5 and np.median(local.max(1)) < 0.55, k
    assert (np.concatenate(sim.ids) >= n).any()  # the furniture has ids after the objects
    assert sim.visible.max() > 50 and len(set(sim.visible.max(0).tolist())) == n  # objects of different sizes


def test_a_frame_without_objects_stops_the_capture(scene):
    layout, K, poses, sim = scene
    away = look_at(layout.focus + [0.0, 0.0, 0.5], layout.focus + [0.0, 0.0, 3.0])  # looks up, away from the scene
    kept = simulate_capture(layout, K, [poses[0], away], W, H, np.random.default_rng(5), voxel_m=0.01, max_points=1500)
    assert kept.visible[1].tolist() == [0] * len(layout.objects) and kept.visible[0].max() >= 20
    assert simulate_capture(layout, K, [poses[0], away], W, H, np.random.default_rng(5), voxel_m=0.01,
                            max_points=1500, min_object_px=1) is None
    # the bound is "at least": the weakest frame's best object passes at its own pixel count, one more fails
    weakest = int(sim.visible.max(1).min())
    run = lambda px: simulate_capture(layout, K, poses, W, H, np.random.default_rng(5), voxel_m=0.01,  # noqa: E731
                                      max_points=1500, min_object_px=px)
    again = run(weakest)
    assert again is not None and again.points.tobytes() == sim.points.tobytes()
    assert run(weakest + 1) is None

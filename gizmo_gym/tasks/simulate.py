"""The one scene simulator: a posed RGB-D capture of a scene layout along given camera poses.

``simulate_capture(layout, K, poses, width, height, rng, ...)`` does, per camera pose in order:
``gizmo_gym.render.render_rgbd`` of the layout's meshes (``layout_meshes``: objects first, so instance id
``k`` is object ``k``; the static furniture follows) -> the sensor's depth-noise model
(``capture.apply_depth_noise``, drawing from ``rng``); then it fuses the noisy frames into the scene cloud
(``capture.fuse_frames``, same ``rng``). The result is deterministic in ``(layout, K, poses, rng state)``.

Synthetic task generation (``gizmo_gym.tasks.generate``) and the synthetic captures of ``upstream.synthetic``
both call it; each chooses its own layout draws and camera poses.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gizmo_gym.render.camera import Camera
from gizmo_gym.render.rgbd import MeshInstance, render_rgbd
from gizmo_gym.tasks.capture import DepthNoise, apply_depth_noise, fuse_frames
from gizmo_gym.tasks.scenes import SceneLayout

__all__ = ["CAMERA_NEAR_M", "CAMERA_FAR_M", "SimulatedCapture", "layout_meshes", "simulate_capture"]

CAMERA_NEAR_M = 0.05
"""Near clipping plane of the capture camera (m): closer than any sensor measures (``DepthNoise.min_range_m``)."""
CAMERA_FAR_M = 20.0
"""Far clipping plane (m): beyond every room wall; the depth model drops what lies past ``max_range_m``."""


@dataclass(eq=False)
class SimulatedCapture:
    """A simulated capture, one list entry per camera pose.

    Attributes:
        K: (3, 3) intrinsics shared by every frame.
        poses: camera-to-world (4, 4) per frame (the given poses).
        rgbs: uint8 (H, W, 3) colour per frame.
        depths: float32 (H, W) sensor depth per frame (m, 0 = missing), after the noise model.
        ids: int32 (H, W) instance ids per frame as ``render_rgbd`` returns them: ``k < len(layout.objects)``
            is object ``k``, larger ids are static meshes, -1 is nothing.
        visible: int64 (frames, objects) pixel count of every object in every frame.
        points, colors: float32 / uint8 (N, 3) cloud fused from the noisy depth.
    """

    K: np.ndarray
    poses: list[np.ndarray]
    rgbs: list[np.ndarray]
    depths: list[np.ndarray]
    ids: list[np.ndarray]
    visible: np.ndarray
    points: np.ndarray
    colors: np.ndarray


def layout_meshes(layout: SceneLayout) -> list[MeshInstance]:
    """The render meshes of a layout: its objects (mesh ``k`` = object ``k``), then its static meshes."""
    meshes = [MeshInstance(o.world_vertices(), o.canonical.faces, o.colors) for o in layout.objects]
    meshes += [MeshInstance(m.vertices, m.faces, c) for m, c in layout.static]
    return meshes


def simulate_capture(layout: SceneLayout, K: np.ndarray, poses: list[np.ndarray], width: int, height: int,
                     rng: np.random.Generator, *, depth_noise: DepthNoise | None = None, voxel_m: float,
                     max_points: int, min_object_px: int = 0) -> SimulatedCapture | None:
    """Render, add sensor noise and fuse a capture of ``layout`` along ``poses`` (module docstring).

    Args:
        layout: the scene (``scenes.build_layout``).
        K: (3, 3) intrinsics (``capture.intrinsics``).
        poses: camera-to-world (4, 4) poses, OpenCV convention.
        width, height: image size in pixels.
        rng: the noise and fusion draws come from it, frame by frame.
        depth_noise: the sensor model (``None``: the defaults).
        voxel_m, max_points: fusion of the scene cloud (``capture.fuse_frames``).
        min_object_px: if > 0, stop at the first frame where no object shows this many pixels (before its
            noise is drawn) and return ``None``: the caller redraws the scene.

    Returns:
        The ``SimulatedCapture``, or ``None`` (see ``min_object_px``).
    """
    meshes = layout_meshes(layout)
    n = len(layout.objects)
    rgbs, depths, ids = [], [], []
    visible = np.zeros((len(poses), n), dtype=np.int64)
    for f, c2w in enumerate(poses):
        cam = Camera(K, c2w, width, height, near=CAMERA_NEAR_M, far=CAMERA_FAR_M)
        rgb, depth, lab = render_rgbd(meshes, cam, light_dir=layout.light_dir, ambient=layout.ambient)
        visible[f] = np.bincount(lab[(lab >= 0) & (lab < n)], minlength=n)
        if min_object_px > 0 and visible[f].max(initial=0) < min_object_px:
            return None
        rgbs.append(rgb)
        depths.append(apply_depth_noise(depth, K, rng, depth_noise))
        ids.append(lab)
    pts, cols = fuse_frames(depths, rgbs, [K] * len(poses), poses, voxel_m=voxel_m, max_points=max_points, rng=rng)
    return SimulatedCapture(K, list(poses), rgbs, depths, ids, visible, pts, cols)

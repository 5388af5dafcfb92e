"""The simulated RGB-D sensor: camera trajectories, the depth-noise model, back-projection and fusion.

Depth-noise model (``DepthNoise``; applied to the renderer's exact depth, in this order):

1. Range: depth outside ``[min_range_m, max_range_m]`` is missing.
2. Edges: a pixel whose depth differs from a 4-neighbour by more than ``edge_rel_jump * z`` (a depth
   discontinuity, where real sensors return mixed or no depth) is missing, dilated by ``edge_dilate_px``.
3. Grazing angles: with ``theta`` the angle between the viewing ray and the surface normal (from the
   exact depth), a pixel is missing with probability
   ``clip((theta - grazing_start_deg) / (grazing_full_deg - grazing_start_deg), 0, 1)``.
4. Dropout: each remaining pixel is missing with probability ``dropout``.
5. Axial noise: ``z += N(0, sigma(z))`` with ``sigma(z) = sigma0_m + sigma2 * (z - 0.4)^2`` (the
   quadratic structured-light model of Nguyen et al., 2012, for a Kinect-like sensor), correlated over
   ``noise_block_px``-pixel blocks plus an independent per-pixel part.
6. Quantisation: stereo disparity ``d = f * baseline_m / z`` rounded to ``1 / subpixel`` px, back to depth,
   then rounded to ``storage_step_m`` (the uint16-millimetre storage of real sensors).

Fusion (``fuse_frames``): valid pixels of every frame are back-projected with their colours to world
coordinates and merged on a voxel grid (mean position and colour per voxel), then capped at
``max_points`` by a seeded random subset. The fused cloud therefore carries the sensor's noise and holes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gizmo_gym.errors import TaskError
from gizmo_gym.render.camera import look_at_pose

__all__ = [
    "DepthNoise",
    "apply_depth_noise",
    "backproject",
    "fuse_frames",
    "voxel_downsample",
    "dilate_mask",
    "look_at",
    "orbit_trajectory",
    "intrinsics",
    "project_points",
]


@dataclass
class DepthNoise:
    """Parameters of the depth-noise model (see the module docstring for the order of the steps).

    Attributes:
        min_range_m: nearest measurable depth (m).
        max_range_m: farthest measurable depth (m).
        edge_rel_jump: relative depth jump to a 4-neighbour that marks a discontinuity.
        edge_dilate_px: pixels by which the discontinuity mask grows.
        grazing_start_deg: incidence angle where depth starts to go missing.
        grazing_full_deg: incidence angle beyond which depth is always missing.
        dropout: probability of an isolated missing pixel.
        sigma0_m: constant part of the axial noise standard deviation (m).
        sigma2: quadratic coefficient of the axial noise (m per m^2 of ``(z - 0.4)``).
        noise_block_px: block size of the spatially correlated half of the axial noise.
        baseline_m: stereo baseline used for disparity quantisation (m).
        subpixel: disparity resolution is ``1 / subpixel`` pixels.
        storage_step_m: final depth quantisation step (m).
        enabled: False returns the exact depth (range-clipped only).
    """

    min_range_m: float = 0.15
    max_range_m: float = 6.0
    edge_rel_jump: float = 0.04
    edge_dilate_px: int = 1
    grazing_start_deg: float = 70.0
    grazing_full_deg: float = 85.0
    dropout: float = 0.005
    sigma0_m: float = 0.0012
    sigma2: float = 0.0019
    noise_block_px: int = 4
    baseline_m: float = 0.075
    subpixel: int = 8
    storage_step_m: float = 0.001
    enabled: bool = True


def intrinsics(width: int, height: int, hfov_deg: float) -> np.ndarray:
    """A pinhole ``K`` with square pixels, principal point at the image centre (integer pixel centres, so
    ``((W - 1) / 2, (H - 1) / 2)``) and horizontal field of view ``hfov_deg``."""
    f = 0.5 * width / np.tan(np.deg2rad(hfov_deg) / 2)
    return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """OpenCV camera-to-world (x right, y down, z forward) at ``eye`` looking at ``target``:
    :func:`gizmo_gym.render.look_at_pose`, with world +x as the up vector when ``up`` is (nearly)
    parallel to the viewing direction, so a trajectory may look straight down."""
    return look_at_pose(eye, target, up, fallback_up=(1.0, 0.0, 0.0))


def orbit_trajectory(center, radius: float, elevation_deg: tuple[float, float], n: int, rng: np.random.Generator,
                     arc_deg: float = 300.0, jitter_m: float = 0.02) -> list[np.ndarray]:
    """``n`` camera poses on a handheld-like arc around ``center``: azimuth sweeps ``arc_deg`` from a random
    start, elevation oscillates in ``elevation_deg``, radius varies by 15 %, the look-at point jitters."""
    center = np.asarray(center, dtype=np.float64)
    a0 = rng.uniform(0, 2 * np.pi)
    poses = []
    for i in range(n):
        t = i / max(n - 1, 1)
        az = a0 + np.deg2rad(arc_deg) * t
        el = np.deg2rad(elevation_deg[0] + (elevation_deg[1] - elevation_deg[0]) * (0.5 + 0.5 * np.sin(2 * np.pi * t + rng.uniform(0, 6.3))))
        r = radius * (1 + 0.15 * np.sin(3 * np.pi * t + rng.uniform(0, 6.3)))
        eye = center + r * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        look = center + rng.normal(0, jitter_m, 3)
        poses.append(look_at(eye + rng.normal(0, jitter_m, 3), look))
    return poses


def backproject(depth: np.ndarray, K: np.ndarray, cam_to_world: np.ndarray | None = None,
                mask: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """World points (N, 3) of the valid (``depth > 0`` and ``mask``) pixels, and their flat pixel indices."""
    h, w = depth.shape
    valid = depth > 0
    if mask is not None:
        valid &= mask
    idx = np.flatnonzero(valid)
    z = depth.reshape(-1)[idx].astype(np.float64)
    u = (idx % w).astype(np.float64)  # integer pixel centres (OpenCV, as gizmo_gym.render)
    v = (idx // w).astype(np.float64)
    pts = np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], axis=1)
    if cam_to_world is not None:
        pts = pts @ cam_to_world[:3, :3].T + cam_to_world[:3, 3]
    return pts, idx


def project_points(points: np.ndarray, K: np.ndarray, cam_to_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates (N, 2) (integer pixel centres: pixel = round(uv)) and camera depth (N,) of world points."""
    w2c = np.linalg.inv(cam_to_world)
    pc = points @ w2c[:3, :3].T + w2c[:3, 3]
    z = pc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = np.stack([K[0, 0] * pc[:, 0] / z + K[0, 2], K[1, 1] * pc[:, 1] / z + K[1, 2]], axis=1)
    return uv, z


def _normals_cos(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """|cos| of the angle between the viewing ray and the surface normal, from an exact depth map."""
    h, w = depth.shape
    u = np.arange(w, dtype=np.float64)
    v = np.arange(h, dtype=np.float64)
    x = (u[None, :] - K[0, 2]) / K[0, 0] * depth
    y = (v[:, None] - K[1, 2]) / K[1, 1] * depth
    p = np.stack([x, y, depth], axis=-1)
    du = np.zeros_like(p)
    dv = np.zeros_like(p)
    du[:, 1:-1] = p[:, 2:] - p[:, :-2]
    dv[1:-1] = p[2:] - p[:-2]
    n = np.cross(du, dv)
    ray = p / np.maximum(np.linalg.norm(p, axis=-1, keepdims=True), 1e-9)
    nn = np.linalg.norm(n, axis=-1)
    cos = np.abs((n * ray).sum(-1)) / np.maximum(nn, 1e-12)
    cos[nn < 1e-12] = 1.0
    return cos


def dilate_mask(m: np.ndarray, r: int) -> np.ndarray:
    """Boolean mask ``m`` grown by ``r`` pixels (4-neighbourhood, ``r`` steps; ``r = 0`` returns a copy)."""
    out = m.copy()
    for _ in range(r):
        o = out.copy()
        o[1:] |= out[:-1]
        o[:-1] |= out[1:]
        o[:, 1:] |= out[:, :-1]
        o[:, :-1] |= out[:, 1:]
        out = o
    return out


def apply_depth_noise(depth: np.ndarray, K: np.ndarray, rng: np.random.Generator, model: DepthNoise | None = None) -> np.ndarray:
    """The sensor's depth (float32, m, 0 = missing) from an exact depth map (0 = nothing hit)."""
    model = model or DepthNoise()
    z = np.asarray(depth, dtype=np.float64)
    if z.ndim != 2:
        raise TaskError(f"depth: expected (H, W), got {z.shape}")
    valid = (z >= model.min_range_m) & (z <= model.max_range_m)
    if not model.enabled:
        return np.where(valid, z, 0.0).astype(np.float32)
    # 2. discontinuities (background = 0 counts as a jump to infinity)
    zz = np.where(z > 0, z, 1e3)
    jump = np.zeros(z.shape, dtype=bool)
    thr = model.edge_rel_jump * zz
    dx = np.abs(zz[:, 1:] - zz[:, :-1])
    dy = np.abs(zz[1:] - zz[:-1])
    jump[:, 1:] |= dx > thr[:, 1:]
    jump[:, :-1] |= dx > thr[:, :-1]
    jump[1:] |= dy > thr[1:]
    jump[:-1] |= dy > thr[:-1]
    valid &= ~dilate_mask(jump, model.edge_dilate_px)
    # 3. grazing angles
    theta = np.rad2deg(np.arccos(np.clip(_normals_cos(z, K), 0, 1)))
    p_miss = np.clip((theta - model.grazing_start_deg) / (model.grazing_full_deg - model.grazing_start_deg), 0, 1)
    valid &= rng.random(z.shape) >= p_miss
    # 4. dropout
    valid &= rng.random(z.shape) >= model.dropout
    # 5. axial noise, half block-correlated, half per pixel
    sigma = model.sigma0_m + model.sigma2 * (z - 0.4) ** 2
    h, w = z.shape
    b = max(int(model.noise_block_px), 1)
    blocks = rng.normal(size=(-(-h // b), -(-w // b)))
    corr = np.repeat(np.repeat(blocks, b, 0), b, 1)[:h, :w]
    noisy = z + sigma * (np.sqrt(0.5) * corr + np.sqrt(0.5) * rng.normal(size=z.shape))
    # 6. quantisation: disparity, then storage
    fb = K[0, 0] * model.baseline_m
    with np.errstate(divide="ignore"):
        disp = np.round(fb / np.maximum(noisy, 1e-6) * model.subpixel) / model.subpixel
        noisy = fb / np.maximum(disp, 1e-9)
    noisy = np.round(noisy / model.storage_step_m) * model.storage_step_m
    out = np.where(valid & (noisy > 0), noisy, 0.0)
    return out.astype(np.float32)


def voxel_downsample(points: np.ndarray, colors: np.ndarray, voxel_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Mean position and colour of the points in each occupied voxel, ordered by voxel key."""
    if len(points) == 0:
        return points.astype(np.float32).reshape(0, 3), colors.astype(np.uint8).reshape(0, 3)
    key = np.floor(points / voxel_m).astype(np.int64)
    key -= key.min(0)
    dims = key.max(0) + 1
    flat = (key[:, 0] * dims[1] + key[:, 1]) * dims[2] + key[:, 2]
    uniq, inv, counts = np.unique(flat, return_inverse=True, return_counts=True)
    out_p = np.zeros((len(uniq), 3))
    out_c = np.zeros((len(uniq), 3))
    for k in range(3):
        out_p[:, k] = np.bincount(inv, weights=points[:, k], minlength=len(uniq))
        out_c[:, k] = np.bincount(inv, weights=colors[:, k].astype(np.float64), minlength=len(uniq))
    out_p /= counts[:, None]
    out_c /= counts[:, None]
    return out_p.astype(np.float32), np.clip(np.round(out_c), 0, 255).astype(np.uint8)


def fuse_frames(depths, rgbs, Ks, cam_to_worlds, *, voxel_m: float = 0.005, max_points: int = 200_000,
                rng: np.random.Generator | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Fuse RGB-D frames into one coloured world point cloud (float32 (N, 3), uint8 (N, 3)), N <= max_points."""
    pts_all, col_all = [], []
    for depth, rgb, K, c2w in zip(depths, rgbs, Ks, cam_to_worlds):
        pts, idx = backproject(depth, K, c2w)
        pts_all.append(pts)
        col_all.append(rgb.reshape(-1, 3)[idx])
    if not pts_all:
        raise TaskError("frames: nothing to fuse")
    pts = np.concatenate(pts_all)
    cols = np.concatenate(col_all)
    if len(pts) == 0:
        raise TaskError("frames: no valid depth in any frame; the scene cloud would be empty")
    p, c = voxel_downsample(pts, cols, voxel_m) if voxel_m > 0 else (pts.astype(np.float32), cols.astype(np.uint8))
    if len(p) > max_points:
        rng = rng or np.random.default_rng(0)
        keep = np.sort(rng.choice(len(p), size=max_points, replace=False))
        p, c = p[keep], c[keep]
    return p, c


def box_of_mask(mask: np.ndarray) -> np.ndarray | None:
    """The 2D box ``[x1, y1, x2, y2]`` (x2, y2 exclusive) of a boolean mask, or None when it is empty."""
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return None
    return np.array([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1], dtype=np.float64)

"""Small geometric helpers of the upstream adapter: gravity-aligned boxes, point-in-box, ray-box slabs,
support-plane heights and Euclidean clustering. Pure numpy/scipy; boxes are ``gizmo_gym.pose.PoseState``.

Convention: ``up`` is the world's unit up vector (the synthetic scenes use +z; 7-Scenes ships a gravity
direction). A gravity-aligned box has its local z along ``up`` and a free yaw about it.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from gizmo_gym.pose import SIZE_MIN_M, PoseState, box_corners
from upstream.errors import CaptureError

__all__ = ["up_frame", "gravity_box", "points_in_box", "box_heights", "ray_box_depths", "support_heights",
           "cluster_points", "footprint_overlap", "footprint_gap"]


def up_frame(up) -> np.ndarray:
    """A rotation whose third column is ``up`` (unit); its transpose maps world to an up-aligned frame."""
    u = np.asarray(up, dtype=np.float64)
    n = np.linalg.norm(u)
    if u.shape != (3,) or not np.isfinite(n) or n < 1e-9:
        raise CaptureError(f"up must be a non-zero 3-vector, got {up!r}")
    u = u / n
    ref = np.array([1.0, 0.0, 0.0]) if abs(u[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = ref - u * (ref @ u)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(u, x), u], axis=1)


def gravity_box(points: np.ndarray, up=(0.0, 0.0, 1.0), *, quantile: float = 0.0) -> PoseState:
    """Box with local z along ``up``, yaw from the PCA of the horizontal coordinates, extents from the
    ``[quantile, 1 - quantile]`` range of the points along each local axis (0 = min/max)."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(p) < 1:
        raise CaptureError("gravity_box needs at least one point")
    u = up_frame(up)
    q = p @ u
    xy = q[:, :2] - q[:, :2].mean(0)
    yaw = 0.0
    if len(p) >= 3:
        w, v = np.linalg.eigh(xy.T @ xy)
        major = v[:, np.argmax(w)]
        yaw = float(np.arctan2(major[1], major[0]))
    c, s = np.cos(yaw), np.sin(yaw)
    rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    rot = u @ rz
    local = p @ rot
    lo = np.quantile(local, quantile, axis=0) if quantile > 0 else local.min(0)
    hi = np.quantile(local, 1 - quantile, axis=0) if quantile > 0 else local.max(0)
    size = np.maximum(hi - lo, SIZE_MIN_M)
    return PoseState(center=rot @ ((lo + hi) / 2), rotation=rot, size=size)


def points_in_box(points: np.ndarray, box: PoseState, margin: float = 0.0) -> np.ndarray:
    """(N,) bool: points inside the box grown by ``margin`` metres on every side."""
    local = (np.asarray(points, dtype=np.float64) - box.center) @ box.rotation
    return (np.abs(local) <= box.size / 2 + margin).all(axis=1)


def box_heights(box: PoseState, up=(0.0, 0.0, 1.0)) -> tuple[float, float]:
    """(bottom, top) of the box's corners along ``up``."""
    h = box_corners(box) @ up_frame(up)[:, 2]
    return float(h.min()), float(h.max())


def _footprint(box: PoseState, u: np.ndarray) -> np.ndarray:
    q = box_corners(box) @ u
    return np.stack([q[:, :2].min(0), q[:, :2].max(0)])


def footprint_overlap(a: PoseState, b: PoseState, up=(0.0, 0.0, 1.0)) -> float:
    """Area of the intersection of the two boxes' horizontal footprints (axis-aligned in the up frame)
    divided by the area of ``a``'s footprint."""
    u = up_frame(up)
    fa, fb = _footprint(a, u), _footprint(b, u)
    inter = np.prod(np.clip(np.minimum(fa[1], fb[1]) - np.maximum(fa[0], fb[0]), 0, None))
    area = np.prod(fa[1] - fa[0])
    return float(inter / area) if area > 0 else 0.0


def footprint_gap(a: PoseState, b: PoseState, up=(0.0, 0.0, 1.0)) -> float:
    """Horizontal gap between the two footprints (0 when they touch or overlap), metres."""
    u = up_frame(up)
    fa, fb = _footprint(a, u), _footprint(b, u)
    gap = np.maximum(0.0, np.maximum(fa[0] - fb[1], fb[0] - fa[1]))
    return float(np.linalg.norm(gap))


def ray_box_depths(origin: np.ndarray, dirs: np.ndarray, box: PoseState) -> tuple[np.ndarray, np.ndarray]:
    """Slab test: ray parameters ``(t_near, t_far)`` (N,) where rays ``origin + t d`` cross the box.

    ``t_near > t_far`` means a miss. With ``d = K^-1 [u, v, 1]`` in world axes, ``t`` is the z-depth.
    """
    o = (np.asarray(origin, float) - box.center) @ box.rotation
    d = np.asarray(dirs, float) @ box.rotation
    half = box.size / 2
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (-half - o) / d
        t2 = (half - o) / d
    lo = np.where(np.isnan(t1), -np.inf, np.minimum(t1, t2))
    hi = np.where(np.isnan(t2), np.inf, np.maximum(t1, t2))
    # a ray parallel to a slab: inside it -> no constraint, outside -> miss
    par = d == 0
    inside_slab = np.abs(o) <= half
    lo = np.where(par, np.where(inside_slab, -np.inf, np.inf), lo)
    hi = np.where(par, np.where(inside_slab, np.inf, -np.inf), hi)
    return lo.max(axis=1), hi.min(axis=1)


def support_heights(points: np.ndarray, up=(0.0, 0.0, 1.0), *, bin_m: float = 0.01, min_fraction: float = 0.05,
                    min_points: int = 200) -> list[float]:
    """Heights (along ``up``) of horizontal support planes: peaks of the height histogram holding at least
    ``min_fraction`` of the points (and ``min_points``), each refined to the median of its inliers. Sorted."""
    h = np.asarray(points, dtype=np.float64).reshape(-1, 3) @ up_frame(up)[:, 2]
    if len(h) < min_points:
        return []
    lo = h.min()
    bins = np.floor((h - lo) / bin_m).astype(np.int64)
    counts = np.bincount(bins)
    # a plane spreads over ~2 bins with noise: sum neighbours
    smooth = counts + np.concatenate([[0], counts[:-1]]) + np.concatenate([counts[1:], [0]])
    need = max(min_points, min_fraction * len(h))
    out = []
    for b in np.argsort(-smooth):
        if smooth[b] < need:
            break
        if smooth[b] < smooth[max(b - 1, 0)] or smooth[b] < smooth[min(b + 1, len(smooth) - 1)]:
            continue
        centre = lo + (b + 0.5) * bin_m
        if any(abs(centre - c) < 3 * bin_m for c in out):
            continue
        near = np.abs(h - centre) <= 1.5 * bin_m
        out.append(float(np.median(h[near])))
    return sorted(out)


def cluster_points(points: np.ndarray, voxel_m: float, min_points: int = 1) -> np.ndarray:
    """Euclidean clustering on a voxel grid (26-connected occupied voxels); (N,) labels, -1 for points of
    clusters smaller than ``min_points``. Labels are 0..K-1, largest cluster first."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(p) == 0:
        return np.zeros(0, dtype=int)
    key = np.floor((p - p.min(0)) / voxel_m).astype(np.int64)
    dims = key.max(0) + 1
    grid = np.zeros(tuple(dims), dtype=bool)
    grid[key[:, 0], key[:, 1], key[:, 2]] = True
    lab, n = ndimage.label(grid, structure=np.ones((3, 3, 3), dtype=bool))
    raw = lab[key[:, 0], key[:, 1], key[:, 2]] - 1
    counts = np.bincount(raw, minlength=n)
    order = np.argsort(-counts, kind="stable")
    remap = np.full(n, -1)
    k = 0
    for c in order:
        if counts[c] >= min_points:
            remap[c] = k
            k += 1
    return remap[raw]

"""Point-cloud helpers of the renderer: Morton ordering, spacing estimate, cropping and a CPU splat.

On llvmpipe, drawing a point costs per-point setup far more than pixels (see the performance notes in
``docs/observation.md``), so the fast CPU path splats the cloud with compiled numba code into a colour
and a camera-depth image that the GL passes then sample. Points are sorted once by a 3D Morton
(Z-order) code so that neighbours in memory are neighbours on screen (cache locality in both the CPU
splat and GL_POINTS).

Splat rule: a point projecting to ``(u, v)`` with pixel radius ``r`` covers every pixel ``(i, j)`` with
``|i - u| <= r`` and ``|j - v| <= r`` (integer pixel centres); ``r = point_radius * fx / z`` for a
pinhole camera, ``point_radius * pixels_per_metre`` for an orthographic one, clamped to
``[0.5, max_radius_px]``; the nearest point wins each pixel.
"""

from __future__ import annotations

import numba
import numpy as np

from gizmo_gym.errors import RenderError

__all__ = ["morton_order", "estimate_point_spacing", "crop_indices", "splat_points"]

#: Largest splat radius (px): a point right in front of the camera covers at most 17 x 17 pixels
#: instead of painting a large square over the view.
MAX_SPLAT_RADIUS_PX = 8.0
#: Spacing (m) assumed when a cloud has fewer than two distinct points: a typical depth-sensor
#: sample spacing at about 1 m.
FALLBACK_SPACING_M = 0.005


def _spread_bits(x: np.ndarray) -> np.ndarray:
    """Insert two zero bits between each of the low 21 bits of ``x`` (uint64)."""
    x = x.astype(np.uint64) & np.uint64(0x1FFFFF)
    x = (x | (x << np.uint64(32))) & np.uint64(0x1F00000000FFFF)
    x = (x | (x << np.uint64(16))) & np.uint64(0x1F0000FF0000FF)
    x = (x | (x << np.uint64(8))) & np.uint64(0x100F00F00F00F00F)
    x = (x | (x << np.uint64(4))) & np.uint64(0x10C30C30C30C30C3)
    x = (x | (x << np.uint64(2))) & np.uint64(0x1249249249249249)
    return x


def morton_order(points: np.ndarray) -> np.ndarray:
    """Indices sorting ``points`` (N, 3) along a 3D Z-order curve over their bounding box (21 bits/axis)."""
    p = np.asarray(points, dtype=np.float64)
    if len(p) == 0:
        return np.zeros(0, dtype=np.int64)
    lo, hi = p.min(axis=0), p.max(axis=0)
    q = ((p - lo) / np.maximum(hi - lo, 1e-12) * (2**21 - 1)).astype(np.uint64)
    code = _spread_bits(q[:, 0]) | (_spread_bits(q[:, 1]) << np.uint64(1)) | (_spread_bits(q[:, 2]) << np.uint64(2))
    return np.argsort(code, kind="stable")


def estimate_point_spacing(points: np.ndarray, sample: int = 2000, seed: int = 0) -> float:
    """Median nearest-neighbour distance (m) of a random sample of ``points`` against all of them."""
    from scipy.spatial import cKDTree

    p = np.asarray(points, dtype=np.float64)
    if len(p) < 2:
        return FALLBACK_SPACING_M
    rng = np.random.default_rng(seed)
    idx = rng.choice(len(p), size=min(sample, len(p)), replace=False)
    d, _ = cKDTree(p).query(p[idx], k=2)
    spacing = float(np.median(d[:, 1]))
    return spacing if spacing > 0 else FALLBACK_SPACING_M


@numba.njit(cache=True, nogil=True)
def _crop_kernel(points, m, half, out):
    n = 0
    for i in range(points.shape[0]):
        x, y, z = points[i, 0], points[i, 1], points[i, 2]
        inside = True
        for a in range(3):
            c = m[a, 0] * x + m[a, 1] * y + m[a, 2] * z + m[a, 3]
            if c < -half[a] or c > half[a]:
                inside = False
                break
        if inside:
            out[n] = i
            n += 1
    return n


def crop_indices(points: np.ndarray, world_to_local: np.ndarray, half_extents: np.ndarray) -> np.ndarray:
    """Indices (ascending, so a Morton order survives) of points inside a box in its local frame.

    Args:
        points: (N, 3) float32 world points.
        world_to_local: (3, 4) rigid world-to-box-frame transform.
        half_extents: (3,) half side lengths of the box (m).
    """
    out = np.empty(len(points), dtype=np.int64)
    n = _crop_kernel(points, np.ascontiguousarray(world_to_local, dtype=np.float64), np.asarray(half_extents, dtype=np.float64), out)
    return out[:n]


@numba.njit(cache=True, nogil=True, fastmath=True, error_model="numpy")
def _splat_kernel(points, colors, idx, m, ortho, fx, skew, cx, fy, cy, radius_m, max_px, near, far, out_color, out_depth, flip):
    h, w = out_depth.shape
    for t in range(idx.shape[0]):
        i = idx[t]
        x, y, z = points[i, 0], points[i, 1], points[i, 2]
        xc = m[0, 0] * x + m[0, 1] * y + m[0, 2] * z + m[0, 3]
        yc = m[1, 0] * x + m[1, 1] * y + m[1, 2] * z + m[1, 3]
        zc = m[2, 0] * x + m[2, 1] * y + m[2, 2] * z + m[2, 3]
        if zc <= near or zc >= far:
            continue
        if ortho:
            u = fx * xc + cx
            v = fy * yc + cy
            r = radius_m * fx
        else:
            u = fx * xc / zc + skew * yc / zc + cx
            v = fy * yc / zc + cy
            r = radius_m * fx / zc
        if r < 0.5:
            r = 0.5
        elif r > max_px:
            r = max_px
        i0 = int(np.ceil(u - r))
        i1 = int(np.floor(u + r))
        j0 = int(np.ceil(v - r))
        j1 = int(np.floor(v + r))
        if i1 < 0 or j1 < 0 or i0 >= w or j0 >= h:
            continue
        if i0 < 0:
            i0 = 0
        if j0 < 0:
            j0 = 0
        if i1 >= w:
            i1 = w - 1
        if j1 >= h:
            j1 = h - 1
        zf = np.float32(zc)
        for j in range(j0, j1 + 1):
            row = h - 1 - j if flip else j
            for ii in range(i0, i1 + 1):
                d = out_depth[row, ii]
                if d == 0.0 or zf < d:
                    out_depth[row, ii] = zf
                    out_color[row, ii, 0] = colors[i, 0]
                    out_color[row, ii, 1] = colors[i, 1]
                    out_color[row, ii, 2] = colors[i, 2]
                    out_color[row, ii, 3] = 255


def splat_points(
    points: np.ndarray,
    colors: np.ndarray,
    camera,
    *,
    indices: np.ndarray | None = None,
    point_radius: float,
    max_radius_px: float = MAX_SPLAT_RADIUS_PX,
    out_color: np.ndarray | None = None,
    out_depth: np.ndarray | None = None,
    gl_rows: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """Splat coloured points into a colour image and a camera-z image (0 = no point), nearest wins.

    Args:
        points: (N, 3) float32 world points (C-contiguous).
        colors: (N, 3) uint8 colours.
        camera: a :class:`~gizmo_gym.render.camera.Camera` or ``OrthoCamera``.
        indices: which points to draw (in this order); all when None.
        point_radius: splat radius in metres (see the module docstring).
        max_radius_px: largest splat radius in pixels.
        out_color: optional (H, W, 4) uint8 buffer to draw into (cleared by the caller).
        out_depth: optional (H, W) float32 buffer, zeros where empty.
        gl_rows: write row ``H - 1 - v`` (bottom-up, ready for a GL texture upload) instead of ``v``.

    Returns:
        ``(color (H, W, 4) uint8 with alpha 255 where a point landed, depth (H, W) float32)``.
    """
    from gizmo_gym.render.camera import OrthoCamera

    pts = np.ascontiguousarray(points, dtype=np.float32)
    cols = np.ascontiguousarray(colors, dtype=np.uint8)
    if pts.ndim != 2 or pts.shape[1] != 3 or cols.shape != pts.shape:
        raise RenderError(f"points (N, 3) and colors (N, 3) needed, got {pts.shape} and {cols.shape}")
    h, w = camera.height, camera.width
    if out_color is None:
        out_color = np.zeros((h, w, 4), dtype=np.uint8)
    if out_depth is None:
        out_depth = np.zeros((h, w), dtype=np.float32)
    idx = np.arange(len(pts), dtype=np.int64) if indices is None else np.ascontiguousarray(indices, dtype=np.int64)
    m = np.ascontiguousarray(camera.world_to_cam[:3], dtype=np.float64)
    if isinstance(camera, OrthoCamera):
        a = camera.pixels_per_metre
        params = (True, a, 0.0, (w - 1) / 2.0, a, (h - 1) / 2.0)
    else:
        k = camera.K
        params = (False, k[0, 0], k[0, 1], k[0, 2], k[1, 1], k[1, 2])
    _splat_kernel(pts, cols, idx, m, *params, float(point_radius), float(max_radius_px), camera.near, camera.far, out_color, out_depth, gl_rows)
    return out_color, out_depth

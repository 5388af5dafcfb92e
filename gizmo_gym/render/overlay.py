"""Screen-space overlay geometry: the yellow box wireframe, the RGB gizmo, and text captions.

Lines are drawn as pixel-space quads (wide GL lines are not portable in a core profile), built here in
numpy from the camera's own projection, so the overlay lands exactly where :meth:`Camera.world_to_pixels`
puts the box corners. Segments crossing the near plane are clipped in the camera frame first.
Captions and axis labels are drawn with Pillow after readback.
"""

from __future__ import annotations

import functools
import math

import numpy as np

from gizmo_gym.pose import BOX_EDGES, PoseState, box_corners

__all__ = [
    "BOX_COLOR",
    "AXIS_COLORS",
    "OUTLINE_COLOR",
    "box_overlay",
    "gizmo_overlay",
    "draw_caption",
    "draw_labels",
    "font",
]

BOX_COLOR = (255, 255, 0)  #: the 3D box wireframe
AXIS_COLORS = ((255, 0, 0), (0, 255, 0), (0, 0, 255))  #: gizmo local x / y / z
OUTLINE_COLOR = (0, 0, 0)  #: dark outline under each gizmo axis, so it reads on any background
#: An axis projecting shorter than this (px) points at or away from the viewer: an arrow that short has
#: no readable head, so a square marker at its tip is drawn instead.
MARKER_BELOW_PX = 6.0


def _clip_segments(a: np.ndarray, b: np.ndarray, near: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Clip camera-frame segments (M, 3) to ``z >= near``; returns (a', b', keep mask)."""
    za, zb = a[:, 2], b[:, 2]
    keep = (za >= near) | (zb >= near)
    a, b = a.copy(), b.copy()
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (near - za) / (zb - za)
    fix_a = keep & (za < near)
    fix_b = keep & (zb < near)
    a[fix_a] = a[fix_a] + t[fix_a, None] * (b[fix_a] - a[fix_a])
    b[fix_b] = a[fix_b] + t[fix_b, None] * (b[fix_b] - a[fix_b])
    return a, b, keep


def _quads(p0: np.ndarray, p1: np.ndarray, half_width: float, color) -> tuple[np.ndarray, np.ndarray]:
    """Two triangles per pixel-space segment (square caps); returns (vertices (6M, 2), colours (6M, 3))."""
    d = p1 - p0
    length = np.linalg.norm(d, axis=1, keepdims=True)
    d = np.where(length > 1e-9, d / np.maximum(length, 1e-9), np.array([[1.0, 0.0]]))
    n = np.stack([-d[:, 1], d[:, 0]], axis=1) * half_width
    e = d * half_width
    a0, a1 = p0 - e + n, p0 - e - n
    b0, b1 = p1 + e + n, p1 + e - n
    verts = np.stack([a0, a1, b0, b0, a1, b1], axis=1).reshape(-1, 2)
    cols = np.broadcast_to(np.asarray(color, dtype=np.float32) / 255.0, (len(verts), 3))
    return verts, cols


def box_overlay(state: PoseState, camera, half_width: float = 1.0):
    """Pixel-space triangles of the 12 box edges in ``BOX_COLOR`` (``(verts (K, 2), colours (K, 3))``)."""
    corners = camera.world_to_camera(box_corners(state))
    edges = np.array(BOX_EDGES)
    a, b, keep = _clip_segments(corners[edges[:, 0]], corners[edges[:, 1]], camera.near)
    if not keep.any():
        return np.zeros((0, 2)), np.zeros((0, 3), np.float32)
    return _quads(camera.camera_to_pixels(a[keep]), camera.camera_to_pixels(b[keep]), half_width, BOX_COLOR)


def gizmo_overlay(state: PoseState, camera, length_m: float, half_width: float = 1.5, head_px: float = 9.0):
    """The gizmo: three arrows from the box centre along local x / y / z, farthest drawn first.

    An axis that points (nearly) along the viewing direction projects to a few pixels only; it is drawn
    as a square marker at its tip so that it stays visible.

    Returns:
        ``(verts (K, 2), colours (K, 3), labels)`` with ``labels`` a list of ``(text, (u, v), rgb)`` for
        the axis letters placed beyond each arrow tip.
    """
    centre = np.asarray(state.center, dtype=np.float64)
    tips = centre[None, :] + (state.rotation * length_m).T  # row i = centre + length * R e_i
    cam = camera.world_to_camera(np.vstack([centre[None], tips]))
    a_all, b_all, keep = _clip_segments(np.repeat(cam[:1], 3, axis=0), cam[1:], camera.near)
    px0 = camera.camera_to_pixels(a_all).tolist()
    px1 = camera.camera_to_pixels(b_all).tolist()
    order = np.argsort(-cam[1:, 2])  # farthest tip first, nearest axis on top
    verts: list = []  # (x, y) pairs, six per quad, three per triangle, in drawing order
    cols: list = []
    labels = []
    for i in order.tolist():
        if not keep[i]:
            continue
        (x0, y0), (x1, y1) = px0[i], px1[i]
        dx, dy = x1 - x0, y1 - y0
        length = math.hypot(dx, dy)
        color = AXIS_COLORS[i]
        if length < MARKER_BELOW_PX:  # pointing at / away from the viewer: a marker at the tip
            for hw, c in ((4.5, OUTLINE_COLOR), (3.0, color)):  # a square of half side hw
                _quad(verts, x1, y1, x1, y1, hw)
                cols.extend([c] * 6)
            labels.append(("xyz"[i], (x1 + 6.0, y1 - 14.0), color))
            continue
        ux, uy = dx / length, dy / length
        nx, ny = -uy, ux
        head = min(head_px, 0.45 * length)
        bx, by = x1 - ux * head, y1 - uy * head
        w_in, w_out = head * 0.55, head * 0.55 + 1.6
        tri = [(x1 + ux, y1 + uy), (bx + nx * w_in, by + ny * w_in), (bx - nx * w_in, by - ny * w_in)]
        ox, oy = bx - ux * 1.2, by - uy * 1.2
        tri_out = [(x1 + ux * 2.5, y1 + uy * 2.5), (ox + nx * w_out, oy + ny * w_out), (ox - nx * w_out, oy - ny * w_out)]
        for hw, c, t in ((half_width + 1.0, OUTLINE_COLOR, tri_out), (half_width, color, tri)):
            _quad(verts, x0, y0, bx, by, hw)
            verts.extend(t)
            cols.extend([c] * 9)
        labels.append(("xyz"[i], (x1 + ux * 10.0 - 4.0, y1 + uy * 10.0 - 7.0), color))
    if not verts:
        return np.zeros((0, 2)), np.zeros((0, 3), np.float32), labels
    return np.array(verts, dtype=np.float64), np.array(cols, dtype=np.float32) / 255.0, labels


def _quad(out: list, x0: float, y0: float, x1: float, y1: float, hw: float) -> None:
    """Append the six vertices of one segment quad (square caps), like :func:`_quads` for a single one."""
    dx, dy = x1 - x0, y1 - y0
    n = math.hypot(dx, dy)
    ux, uy = (dx / n, dy / n) if n > 1e-9 else (1.0, 0.0)
    ex, ey, nx, ny = ux * hw, uy * hw, -uy * hw, ux * hw
    a0, a1 = (x0 - ex + nx, y0 - ey + ny), (x0 - ex - nx, y0 - ey - ny)
    b0, b1 = (x1 + ex + nx, y1 + ey + ny), (x1 + ex - nx, y1 + ey - ny)
    out.extend([a0, a1, b0, b0, a1, b1])


@functools.lru_cache(maxsize=4)
def font(size: int = 13):
    """Pillow's built-in scalable font at ``size`` px (bitmap default when FreeType is missing)."""
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1
        return ImageFont.load_default()


@functools.lru_cache(maxsize=512)
def _text_patch(text: str, size: int, fill: tuple, stroke: int) -> tuple[np.ndarray, np.ndarray]:
    """``text`` rasterised once: ``(rgb (h, w, 3) float32, alpha (h, w, 1) float32)``, cached."""
    from PIL import Image, ImageDraw

    f = font(size)
    probe = ImageDraw.Draw(Image.new("RGBA", (1, 1)))
    x0, y0, x1, y1 = probe.textbbox((0, 0), text, font=f, stroke_width=stroke)
    im = Image.new("RGBA", (max(1, x1 - min(x0, 0)), max(1, y1 - min(y0, 0))), (0, 0, 0, 0))
    ImageDraw.Draw(im).text((-min(x0, 0), -min(y0, 0)), text, fill=fill + (255,), font=f, stroke_width=stroke, stroke_fill=(0, 0, 0, 255))
    a = np.asarray(im, dtype=np.float32) / 255.0
    return a[:, :, :3] * 255.0, a[:, :, 3:]


def _paste(img: np.ndarray, rgb: np.ndarray, alpha: np.ndarray, x: int, y: int) -> None:
    h, w = img.shape[:2]
    ph, pw = alpha.shape[:2]
    x0, y0, x1, y1 = max(x, 0), max(y, 0), min(x + pw, w), min(y + ph, h)
    if x1 <= x0 or y1 <= y0:
        return
    a = alpha[y0 - y : y1 - y, x0 - x : x1 - x]
    src = rgb[y0 - y : y1 - y, x0 - x : x1 - x]
    dst = img[y0:y1, x0:x1]
    dst[...] = np.rint(dst * (1.0 - a) + src * a).astype(np.uint8)


def draw_caption(img: np.ndarray, text: str, size: int = 13) -> np.ndarray:
    """Draw ``text`` white on a black band in the top-left corner (in place, returns ``img``)."""
    rgb, alpha = _text_patch(text, size, (255, 255, 255), 0)
    h, w = alpha.shape[:2]
    img[: h + 6, : w + 8] = 0
    _paste(img, rgb, alpha, 4, 3)
    return img


def draw_labels(img: np.ndarray, labels, size: int = 14) -> np.ndarray:
    """Draw the gizmo's axis letters (``(text, (u, v), rgb)``) with a black outline, in place."""
    h, w = img.shape[:2]
    for text, (u, v), color in labels:
        rgb, alpha = _text_patch(text, size, tuple(int(c) for c in color), 2)
        u = int(np.clip(u, 0, w - alpha.shape[1]))
        v = int(np.clip(v, 0, h - alpha.shape[0]))
        _paste(img, rgb, alpha, u, v)
    return img

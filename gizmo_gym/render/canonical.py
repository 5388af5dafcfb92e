"""Orthographic views along the asset's local axes, composited on the CPU from canonical G-buffers.

An orthographic view looking along a signed local axis of the box sees the canonical asset (the mesh in
its unit box) through a fixed linear map: the two visible local axes are scaled by the box size and the
image is framed on them, the depth axis is scaled too. Rotation and position of the box do not enter at
all (the camera follows the box). So the asset part of such a view is rendered here ONCE per task and
axis, at the canonical size, into a "G-buffer" — colour, face normal and height along the view axis per
texel — and each step only resamples it:

    * texel ``(i_c, j_c)`` of output pixel ``(i, j)``: ``i_c = round(alpha_u i + beta_u)`` (separable,
      axis-aligned), from the view's pixel scale and the size of the local axis shown as "right" / "up";
    * shading: the canonical face normal ``n_c`` scaled by ``1 / size`` per axis and renormalised is the
      exact face normal of the scaled mesh (a linear map sends normals through its inverse transpose),
      lit with the same headlight and ambient term as the GL mesh shader;
    * camera depth: ``z = dist - size_axis * h`` with ``h`` the canonical height towards the camera.

The G-buffer has at least two texels per output pixel along the larger visible axis (``canonical_resolution``),
so a silhouette lands within a quarter pixel of where a direct GL render puts it. The point-cloud splat
(CPU, see :mod:`~gizmo_gym.render.splat`), the occlusion cue and the GL-drawn box / gizmo overlay are then
combined per pixel by one compiled kernel (:func:`composite_view`); a view drawn without the asset
composites an empty G-buffer (:meth:`CanonicalView.empty`), so only the cloud and the overlay remain. On llvmpipe this replaces a
rasterisation of every asset triangle in every orthographic view (about 15 ms each for 20k triangles
filling the view) by a resample of about 1 ms.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from gizmo_gym.errors import RenderError
from gizmo_gym.pose import AXIS_VECTORS
from gizmo_gym.render.camera import OrthoCamera

__all__ = [
    "ORTHO_UP",
    "signed_axis",
    "ortho_frame",
    "ortho_view_camera",
    "canonical_resolution",
    "canonical_camera",
    "CanonicalView",
    "composite_view",
]

#: Signed view axis -> the local axis shown as image "up" in that orthographic view.
ORTHO_UP = {"+x": "z", "-x": "z", "+y": "z", "-y": "z", "+z": "y", "-z": "y"}
#: G-buffer texels per output pixel along the larger visible box side: with nearest-texel resampling a
#: silhouette then lands within a quarter pixel of where a direct GL render puts it.
TEXELS_PER_PIXEL = 2.0
#: Half side (canonical units) of the square a canonical G-buffer covers: the unit box plus 1 % per
#: side, so the silhouette never touches the G-buffer's border.
CANONICAL_HALF_WIDTH = 0.51
#: Largest canonical G-buffer side (texels): bounds the texture size and the memory (14 bytes per
#: texel and axis) at very large image sizes.
MAX_CANONICAL_RESOLUTION = 4096
#: Distance (canonical units) between a canonical G-buffer camera and the unit box's bounding sphere.
CANONICAL_CAMERA_CLEARANCE = 0.1
#: Gap (m) between an orthographic view's camera and the box's bounding sphere grown by the cloud crop
#: margin: the near plane (0.01 m) never clips the cropped cloud.
ORTHO_CAMERA_CLEARANCE_M = 0.05


def signed_axis(axis: str) -> str:
    """``"x"`` / ``"+x"`` / ``"-y"`` … normalised to the signed form ``"+x"`` (RenderError if unknown)."""
    a = str(axis).strip().lower()
    a = a if a[:1] in "+-" else "+" + a
    if a not in ORTHO_UP:
        raise RenderError(f"orthographic axis must be one of x, y, z, +x, -x, +y, -y, +z, -z; got {axis!r}")
    return a


def _frame(a: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    e = np.asarray(AXIS_VECTORS[a.lstrip("+")], dtype=np.float64)
    up = np.asarray(AXIS_VECTORS[ORTHO_UP[a]], dtype=np.float64)
    out = (e, up, np.cross(up, e))
    for v in out:
        v.flags.writeable = False
    return out


_FRAMES = {a: _frame(a) for a in ORTHO_UP}


def ortho_frame(axis: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Local-frame unit vectors of view ``axis``: ``(toward camera e, image up u, image right u x e)``.

    The same for every pose: the orthographic camera is attached to the box. Read-only arrays.
    """
    return _FRAMES[signed_axis(axis)]


def ortho_view_camera(state, axis: str, image_size: int, ortho_margin: float, crop_margin: float) -> OrthoCamera:
    """The camera of orthographic view ``axis`` of the box ``state`` (a :class:`~gizmo_gym.pose.PoseState`).

    It sits on the box's local ``axis`` outside the cloud crop (the box grown by ``crop_margin *
    max(size)``) and looks back along it; image right and up as in :func:`ortho_frame`; the larger
    visible box side plus ``ortho_margin`` of it on each side fills the ``image_size`` square.
    """
    e, up, right_local = ortho_frame(axis)
    r = state.rotation
    fwd, down, right = -(r @ e), -(r @ up), r @ right_local
    size = state.size
    visible = [size[i] for i in range(3) if e[i] == 0]
    half = 0.5 * max(visible) * (1.0 + 2.0 * ortho_margin)
    pad = crop_margin * float(size.max())
    dist = 0.5 * float(np.linalg.norm(size)) + pad + ORTHO_CAMERA_CLEARANCE_M
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2] = right, down, fwd
    pose[:3, 3] = state.center + (r @ e) * dist
    return OrthoCamera(pose, half, image_size, image_size, near=0.01, far=2.0 * dist + 1.0)


def canonical_resolution(image_size: int, ortho_margin: float, half_width: float) -> int:
    """Side (texels) of a canonical G-buffer: >= 2 texels per output pixel along the larger visible axis.

    The larger visible box side spans ``image_size / (1 + 2 ortho_margin)`` output pixels; the G-buffer
    covers ``2 half_width`` canonical units (a little more than the unit box).
    """
    return int(np.ceil(TEXELS_PER_PIXEL * image_size * 2.0 * half_width / (1.0 + 2.0 * ortho_margin)))


def canonical_camera(axis: str, resolution: int) -> tuple[OrthoCamera, float]:
    """The camera of the canonical G-buffer of view ``axis``, and its distance from the box centre.

    It looks at the unit box along ``-e`` (``e`` the view's local axis) with the view's image right and
    up, and covers ``2 * CANONICAL_HALF_WIDTH`` units on ``resolution`` texels a side.
    """
    e, up, right = ortho_frame(axis)
    dist = 0.5 * np.sqrt(3.0) + CANONICAL_CAMERA_CLEARANCE
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = right, -up, -e, e * dist
    return OrthoCamera(pose, CANONICAL_HALF_WIDTH, resolution, resolution, near=0.01, far=2.0 * dist + 1.0), dist


@dataclass
class CanonicalView:
    """The asset seen along one signed local axis at unit size (rows top-down, image convention).

    Attributes:
        axis: signed view axis, e.g. ``"+x"``.
        color: (R, R, 4) uint8 asset colour, alpha 255 where the asset covers the texel, 0 elsewhere.
        normal: (R, R, 3) int16 face normal in the canonical camera frame, facing the camera, times
            32767 (the composite renormalises, so the scale drops out).
        height: (R, R) float32 canonical coordinate of the surface along the axis towards the camera.
        half_width: half side of the square the G-buffer covers (canonical units, centred on the box).
    """

    axis: str
    color: np.ndarray
    normal: np.ndarray
    height: np.ndarray
    half_width: float

    @property
    def resolution(self) -> int:
        return self.color.shape[0]

    @classmethod
    def empty(cls, axis: str) -> "CanonicalView":
        """A view of ``axis`` with no asset (one texel, alpha 0): the composite shows cloud and overlay only."""
        return cls(signed_axis(axis), np.zeros((1, 1, 4), np.uint8), np.zeros((1, 1, 3), np.int16),
                   np.zeros((1, 1), np.float32), CANONICAL_HALF_WIDTH)

    @classmethod
    def from_gbuffer(cls, axis: str, color: np.ndarray, geom: np.ndarray, dist: float) -> "CanonicalView":
        """From the G-buffer render of :func:`canonical_camera` (rows top-down): ``color`` (R, R, 4)
        uint8 and ``geom`` (R, R, 4) float32 = (unit face normal, camera z), at camera distance ``dist``."""
        normal = np.rint(np.clip(geom[..., :3], -1.0, 1.0) * 32767.0).astype(np.int16)
        height = np.where(color[..., 3] > 0, dist - geom[..., 3], 0.0).astype(np.float32)
        return cls(axis, np.ascontiguousarray(color), normal, height, CANONICAL_HALF_WIDTH)


@numba.njit(cache=True, nogil=True, fastmath=True, error_model="numpy")
def _composite_kernel(
    g_color, g_normal, g_height, au, bu, av, bv, s_r, s_d, s_a, dist, light, ambient,
    cloud_color, cloud_depth, has_cloud, overlay, ox, bg, occ, occ_alpha, tol, cap, out,
):
    h, w = out.shape[0], out.shape[1]
    rc = g_color.shape[0]
    cols = np.empty(w, np.int64)  # canonical texel column of each output column (-1: outside)
    for i in range(w):
        uc = int(np.floor(au * i + bu + 0.5))
        cols[i] = uc if 0 <= uc < rc else -1
    l0, l1, l2 = light[0] / s_r, light[1] / s_d, light[2] / s_a  # n_scaled . light = (n / s) . light
    q0, q1, q2 = 1.0 / (s_r * s_r), 1.0 / (s_d * s_d), 1.0 / (s_a * s_a)
    keep = 1.0 - occ_alpha
    g0, g1, g2 = occ_alpha * occ[0] + 0.5, occ_alpha * occ[1] + 0.5, occ_alpha * occ[2] + 0.5
    for j in range(h):
        vc = int(np.floor(av * j + bv + 0.5))
        row_ok = 0 <= vc < rc
        oj = h - 1 - j  # GL rows are bottom-up
        for i in range(w):
            if overlay[oj, ox + i, 3] > 0:
                out[j, i, 0] = overlay[oj, ox + i, 0]
                out[j, i, 1] = overlay[oj, ox + i, 1]
                out[j, i, 2] = overlay[oj, ox + i, 2]
                continue
            cz = cloud_depth[j, i] if has_cloud else np.float32(0.0)
            uc = cols[i] if row_ok else -1
            if uc >= 0 and g_color[vc, uc, 3] > 0:
                nx, ny, nz = float(g_normal[vc, uc, 0]), float(g_normal[vc, uc, 1]), float(g_normal[vc, uc, 2])
                n2 = nx * nx * q0 + ny * ny * q1 + nz * nz * q2
                if cz > 0.0:
                    # tolerance along the surface normal -> along the view ray: / cos, at most cap
                    cos = abs(nz / s_a) / np.sqrt(n2) if n2 > 0.0 else 1.0
                    t = tol / cos if cos * cap > tol else cap
                    if cz < dist - s_a * g_height[vc, uc] - t:
                        out[j, i, 0] = np.uint8(min(255.0, keep * cloud_color[j, i, 0] + g0))
                        out[j, i, 1] = np.uint8(min(255.0, keep * cloud_color[j, i, 1] + g1))
                        out[j, i, 2] = np.uint8(min(255.0, keep * cloud_color[j, i, 2] + g2))
                        continue
                lam = (nx * l0 + ny * l1 + nz * l2) / np.sqrt(n2) if n2 > 0.0 else 0.0
                f = ambient + (1.0 - ambient) * max(lam, 0.0)
                out[j, i, 0] = np.uint8(min(255.0, g_color[vc, uc, 0] * f + 0.5))
                out[j, i, 1] = np.uint8(min(255.0, g_color[vc, uc, 1] * f + 0.5))
                out[j, i, 2] = np.uint8(min(255.0, g_color[vc, uc, 2] * f + 0.5))
            elif cz > 0.0:
                out[j, i, 0] = cloud_color[j, i, 0]
                out[j, i, 1] = cloud_color[j, i, 1]
                out[j, i, 2] = cloud_color[j, i, 2]
            else:
                out[j, i, 0] = bg[0]
                out[j, i, 1] = bg[1]
                out[j, i, 2] = bg[2]


def composite_view(
    view: CanonicalView,
    state,
    camera,
    overlay: np.ndarray,
    *,
    cloud: tuple[np.ndarray, np.ndarray] | None,
    light_cam: np.ndarray,
    ambient: float,
    background: np.ndarray,
    occ_color: np.ndarray,
    occ_alpha: float,
    occ_tol: float,
    occ_cap: float | None = None,
    overlay_column: int = 0,
    out: np.ndarray | None = None,
) -> np.ndarray:
    """One orthographic view: the resampled asset, the cloud, the occlusion cue and the overlay.

    Args:
        view: the G-buffer of the view's axis.
        state: the box's :class:`~gizmo_gym.pose.PoseState` (its size and centre are used).
        camera: the view's :class:`~gizmo_gym.render.camera.OrthoCamera`, looking along ``-view.axis``
            of the box (as ``ObservationRenderer.ortho_camera`` builds it).
        overlay: (H, >= overlay_column + W, 4) uint8 box / gizmo pixels in GL row order (bottom-up), alpha
            > 0 where drawn: the view's columns start at ``overlay_column`` (a tile of a wider strip).
        cloud: ``(colour (H, W, 4) uint8, camera z (H, W) float32, 0 = none)`` in image rows, or None.
        light_cam: (3,) unit vector towards the light, camera frame.
        ambient: ambient term of the shading.
        background: (3,) uint8 colour of empty pixels.
        occ_color: (3,) float colour of the occlusion cue, 0..255.
        occ_alpha: its opacity.
        occ_tol: the cloud must be this much (m) in front of the asset surface, measured along the
            surface normal (so ``occ_tol / cos`` along the view ray), to count as in front of it ...
        occ_cap: ... but never more than this along the ray (m); default ``occ_tol`` (no slope term).
        out: optional (H, W, 3) uint8 output buffer.

    Returns:
        (H, W, 3) uint8 image, rows top-down.
    """
    h, w = camera.height, camera.width
    if overlay.ndim != 3 or overlay.shape[0] != h or overlay.shape[1] < overlay_column + w or overlay.shape[2] != 4:
        raise RenderError(f"overlay must be (H={h}, >= {overlay_column + w}, 4), got {overlay.shape}")
    if out is None:
        out = np.empty((h, w, 3), np.uint8)
    e, up, right = ortho_frame(view.axis)
    s = np.asarray(state.size, dtype=np.float64)
    s_r, s_d, s_a = (float(s[int(np.argmax(np.abs(v)))]) for v in (right, up, e))
    a = camera.pixels_per_metre
    rc = view.resolution
    a_c = rc / (2.0 * view.half_width)  # texels per canonical unit
    au, av = a_c / (a * s_r), a_c / (a * s_d)
    bu, bv = (rc - 1) / 2.0 - au * (w - 1) / 2.0, (rc - 1) / 2.0 - av * (h - 1) / 2.0
    # distance of the image plane from the box centre along the axis towards the camera
    dist = float(np.dot(camera.cam_to_world[:3, 3] - np.asarray(state.center, dtype=np.float64), -camera.cam_to_world[:3, 2]))
    if cloud is None:
        cc, cd, has = np.zeros((1, 1, 4), np.uint8), np.zeros((1, 1), np.float32), False
    else:
        cc, cd, has = cloud[0], cloud[1], True
    _composite_kernel(
        view.color, view.normal, view.height, au, bu, av, bv, s_r, s_d, s_a, dist,
        np.asarray(light_cam, dtype=np.float64), float(ambient), cc, cd, has, overlay, int(overlay_column),
        np.asarray(background, dtype=np.uint8), np.asarray(occ_color, dtype=np.float64), float(occ_alpha), float(occ_tol),
        float(occ_tol if occ_cap is None else max(occ_cap, occ_tol)), out,
    )
    return out

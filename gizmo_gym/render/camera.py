"""Cameras of the renderer: a pinhole capture camera (OpenCV convention) and an orthographic camera.

Conventions (both cameras):
    * Camera frame: x right, y down, z forward (OpenCV). ``cam_to_world`` is the 4x4 rigid transform
      from camera to world coordinates.
    * Pixels: the centre of the pixel in column ``i``, row ``j`` has coordinates ``(u, v) = (i, j)``
      (integer centres, as OpenCV and the YCB-Video / BOP intrinsics use). A point projecting to
      ``(u, v)`` lands in pixel ``(round(u), round(v))``; the image covers ``u`` in ``[-0.5, W - 0.5)``.
    * Depth is ``z`` in the camera frame (metres along the optical axis), not the ray length.

Pinhole: ``(u, v, 1)^T = K X_cam / z``. Orthographic: ``u = a x + c_u``, ``v = a y + c_v`` with
``a = W / (2 half_width)`` pixels per metre and ``(c_u, c_v) = ((W - 1) / 2, (H - 1) / 2)``.

Each camera also gives the OpenGL clip matrix that reproduces exactly this pixel mapping on a
``W x H`` viewport whose row 0 is the top of the returned image (see ``gl_projection``).
This module imports only numpy and the project's errors.
"""

from __future__ import annotations

import abc

import numpy as np

from gizmo_gym.errors import RenderError

__all__ = ["Camera", "OrthoCamera", "look_at_pose"]


#: ``|z x up|`` below which ``look_at_pose`` switches to ``fallback_up``: the image's right axis would
#: come from the up vector's last few significant digits (the capture trajectories' threshold).
_PARALLEL_FALLBACK = 1e-6


def _check_pose(cam_to_world) -> np.ndarray:
    m = np.array(cam_to_world, dtype=np.float64)
    if m.shape != (4, 4) or not np.isfinite(m).all():
        raise RenderError(f"cam_to_world must be a finite (4, 4) matrix, got shape {m.shape}")
    r = m[:3, :3]
    if not np.allclose(r.T @ r, np.eye(3), atol=1e-5) or np.linalg.det(r) < 0 or not np.allclose(m[3], [0, 0, 0, 1]):
        raise RenderError("cam_to_world must be a rigid transform (proper rotation, last row 0 0 0 1)")
    return m


def _check_size(width, height) -> tuple[int, int]:
    if int(width) != width or int(height) != height or width < 1 or height < 1 or width > 16384 or height > 16384:
        raise RenderError(f"image size must be integers in [1, 16384], got {width}x{height}")
    return int(width), int(height)


def look_at_pose(eye, target, up=(0.0, 0.0, 1.0), *, fallback_up=None) -> np.ndarray:
    """The OpenCV-convention ``cam_to_world`` of a camera at ``eye`` looking at ``target``.

    The image's "up" (-y) is as close to ``up`` (world) as the viewing direction allows. With
    ``fallback_up`` given, an ``up`` (nearly) parallel to the unit viewing direction ``z``
    (``|z x up| < 1e-6``) is replaced by ``fallback_up`` instead of raising.

    Raises:
        RenderError: if ``eye == target`` or the up vector in use is parallel to the viewing direction.
    """
    eye, target, up = (np.asarray(a, dtype=np.float64).reshape(3) for a in (eye, target, up))
    f = target - eye
    if np.linalg.norm(f) < 1e-12:
        raise RenderError("look_at: eye and target coincide")
    z = f / np.linalg.norm(f)
    x = np.cross(z, up)
    if fallback_up is not None and np.linalg.norm(x) < _PARALLEL_FALLBACK:
        x = np.cross(z, np.asarray(fallback_up, dtype=np.float64).reshape(3))
    if np.linalg.norm(x) < 1e-9:
        raise RenderError("look_at: `up` is parallel to the viewing direction; pass another up vector")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = x, y, z, eye
    return m


class _CameraBase(abc.ABC):
    """Shared pose handling: ``cam_to_world``, ``world_to_cam`` and point transforms."""

    width: int
    height: int
    near: float
    far: float

    def _set_pose(self, cam_to_world) -> None:
        self.cam_to_world = _check_pose(cam_to_world)
        inv = np.eye(4)
        r, t = self.cam_to_world[:3, :3], self.cam_to_world[:3, 3]
        inv[:3, :3], inv[:3, 3] = r.T, -r.T @ t
        self.world_to_cam = inv
        if not (0 < self.near < self.far and np.isfinite(self.far)):
            raise RenderError(f"need 0 < near < far, got near={self.near}, far={self.far}")

    @property
    def position(self) -> np.ndarray:
        """Camera centre in world coordinates (for an orthographic camera: the centre of its image plane)."""
        return self.cam_to_world[:3, 3].copy()

    def world_to_camera(self, points) -> np.ndarray:
        """World points (N, 3) in the camera frame (N, 3)."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        return p @ self.world_to_cam[:3, :3].T + self.world_to_cam[:3, 3]

    def world_to_pixels(self, points) -> tuple[np.ndarray, np.ndarray]:
        """Project world points (N, 3): ``(uv (N, 2), depth (N,))``, depth = camera-frame z in metres.

        Points behind a pinhole camera (z <= 0) get non-finite ``uv``; check ``depth > 0``.
        """
        pc = self.world_to_camera(points)
        return self.camera_to_pixels(pc), pc[:, 2].copy()

    @abc.abstractmethod
    def camera_to_pixels(self, pc: np.ndarray) -> np.ndarray:
        """Camera-frame points (N, 3) to pixel coordinates (N, 2)."""

    def gl_view_projection(self) -> np.ndarray:
        """World-to-clip 4x4 (float64): ``gl_projection() @ world_to_cam``."""
        return self.gl_projection() @ self.world_to_cam

    @abc.abstractmethod
    def gl_projection(self) -> np.ndarray:
        """Camera-to-clip 4x4 (float64) in OpenGL's conventions."""


class Camera(_CameraBase):
    """A pinhole camera: intrinsics ``K`` for a ``width x height`` image and its pose.

    Args:
        K: (3, 3) intrinsics ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]`` in pixels (integer pixel centres).
        cam_to_world: (4, 4) rigid camera-to-world transform (x right, y down, z forward).
        width: image width in pixels.
        height: image height in pixels.
        near: near clipping distance (m); geometry closer than this is not drawn.
        far: far clipping distance (m).

    Example:
        >>> K = np.array([[100.0, 0, 31.5], [0, 100.0, 23.5], [0, 0, 1]])
        >>> cam = Camera(K, np.eye(4), 64, 48)
        >>> uv, z = cam.world_to_pixels([[0.0, 0.0, 2.0]])
        >>> uv.tolist(), z.tolist()
        ([[31.5, 23.5]], [2.0])
    """

    def __init__(self, K, cam_to_world, width: int, height: int, *, near: float = 0.01, far: float = 100.0):
        k = np.array(K, dtype=np.float64)
        if k.shape != (3, 3) or not np.isfinite(k).all() or k[0, 0] <= 0 or k[1, 1] <= 0:
            raise RenderError(f"K must be a finite (3, 3) matrix with fx, fy > 0, got {k.tolist()}")
        if not np.allclose(k[2], [0, 0, 1]) or abs(k[1, 0]) > 1e-12:
            raise RenderError("K must have the form [[fx, s, cx], [0, fy, cy], [0, 0, 1]]")
        self.K = k
        self.width, self.height = _check_size(width, height)
        self.near, self.far = float(near), float(far)
        self._set_pose(cam_to_world)

    @classmethod
    def look_at(cls, eye, target, up, K, w: int, h: int, **kw) -> "Camera":
        """A camera at ``eye`` looking at ``target`` with image-up along ``up`` (see :func:`look_at_pose`)."""
        return cls(K, look_at_pose(eye, target, up), w, h, **kw)

    @staticmethod
    def intrinsics_from_fov(fov_y_deg: float, width: int, height: int) -> np.ndarray:
        """Square-pixel ``K`` with the given vertical field of view and the principal point at the centre."""
        f = 0.5 * height / np.tan(np.deg2rad(fov_y_deg) / 2.0)
        return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])

    def camera_to_pixels(self, pc: np.ndarray) -> np.ndarray:
        pc = np.asarray(pc, dtype=np.float64).reshape(-1, 3)
        z = pc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            x, y = pc[:, 0] / z, pc[:, 1] / z
        k = self.K
        return np.stack([k[0, 0] * x + k[0, 1] * y + k[0, 2], k[1, 1] * y + k[1, 2]], axis=1)

    def gl_projection(self) -> np.ndarray:
        """Clip-from-camera 4x4 reproducing ``K`` on a W x H viewport (integer pixel centres).

        Window x = u + 0.5 and window y = H - (v + 0.5) (GL's origin is bottom-left), so reading the
        framebuffer and flipping it vertically gives the image in row-0-at-top order. Clip w = z; NDC
        depth goes from -1 at ``near`` to +1 at ``far``.
        """
        w, h, k, n, f = self.width, self.height, self.K, self.near, self.far
        p = np.zeros((4, 4))
        p[0, 0], p[0, 1], p[0, 2] = 2 * k[0, 0] / w, 2 * k[0, 1] / w, 2 * (k[0, 2] + 0.5) / w - 1
        p[1, 1], p[1, 2] = -2 * k[1, 1] / h, 1 - 2 * (k[1, 2] + 0.5) / h
        p[2, 2], p[2, 3] = (f + n) / (f - n), -2 * f * n / (f - n)
        p[3, 2] = 1.0
        return p

    def scaled_to(self, size: int) -> tuple["Camera", tuple[int, int, int, int]]:
        """This camera letterboxed into a ``size x size`` image (aspect ratio kept, bars centred).

        Returns:
            ``(camera, (x0, y0, new_w, new_h))``: the square camera and where the capture image lands
            once resized to ``new_w x new_h`` and pasted at column ``x0``, row ``y0``. Each axis keeps
            the integer-centre convention: ``u' = sx (u + 0.5) - 0.5 + x0`` with ``sx = new_w / W``.
        """
        scale = size / max(self.width, self.height)
        new_w = max(1, int(round(self.width * scale)))
        new_h = max(1, int(round(self.height * scale)))
        x0, y0 = (size - new_w) // 2, (size - new_h) // 2
        sx, sy = new_w / self.width, new_h / self.height
        k = self.K
        k2 = np.array(
            [
                [sx * k[0, 0], sx * k[0, 1], sx * (k[0, 2] + 0.5) - 0.5 + x0],
                [0.0, sy * k[1, 1], sy * (k[1, 2] + 0.5) - 0.5 + y0],
                [0.0, 0.0, 1.0],
            ]
        )
        return Camera(k2, self.cam_to_world, size, size, near=self.near, far=self.far), (x0, y0, new_w, new_h)

    def __repr__(self) -> str:
        return f"Camera({self.width}x{self.height}, fx={self.K[0, 0]:.2f}, fy={self.K[1, 1]:.2f}, at {np.round(self.position, 3).tolist()})"


class OrthoCamera(_CameraBase):
    """An orthographic camera: parallel projection along its z axis.

    Args:
        cam_to_world: (4, 4) rigid transform; the camera looks along its +z, x right, y down.
        half_width: half the horizontal extent of the view (m); pixels are square, so the vertical
            half extent is ``half_width * height / width``.
        width: image width in pixels.
        height: image height in pixels.
        near: nearest drawn camera-frame z (m), > 0: place the camera in front of everything to draw.
        far: farthest drawn camera-frame z (m).

    Example:
        >>> cam = OrthoCamera(np.eye(4), half_width=1.0, width=4, height=4)
        >>> cam.world_to_pixels([[1.0, -1.0, 5.0]])[0].tolist()  # right edge, top edge of the image
        [[3.5, -0.5]]
    """

    def __init__(self, cam_to_world, half_width: float, width: int, height: int, *, near: float = 0.01, far: float = 100.0):
        if not (np.isfinite(half_width) and half_width > 0):
            raise RenderError(f"half_width must be a positive finite number, got {half_width}")
        self.half_width = float(half_width)
        self.width, self.height = _check_size(width, height)
        self.near, self.far = float(near), float(far)
        self._set_pose(cam_to_world)

    @property
    def pixels_per_metre(self) -> float:
        return self.width / (2.0 * self.half_width)

    def camera_to_pixels(self, pc: np.ndarray) -> np.ndarray:
        pc = np.asarray(pc, dtype=np.float64).reshape(-1, 3)
        a = self.pixels_per_metre
        return np.stack([a * pc[:, 0] + (self.width - 1) / 2.0, a * pc[:, 1] + (self.height - 1) / 2.0], axis=1)

    def gl_projection(self) -> np.ndarray:
        """Clip-from-camera 4x4 (w = 1) matching :meth:`camera_to_pixels` on a W x H viewport."""
        a, n, f = self.pixels_per_metre, self.near, self.far
        p = np.zeros((4, 4))
        p[0, 0] = 2 * a / self.width
        p[1, 1] = -2 * a / self.height
        p[2, 2], p[2, 3] = 2 / (f - n), -(f + n) / (f - n)
        p[3, 3] = 1.0
        return p

    def __repr__(self) -> str:
        return f"OrthoCamera({self.width}x{self.height}, half_width={self.half_width:.4f}, at {np.round(self.position, 3).tolist()})"

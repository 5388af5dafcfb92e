"""The GizmoAct renderer: headless moderngl on EGL (llvmpipe on a CPU, the GPU's EGL driver where present).

* :mod:`~gizmo_gym.render.context` — one lazily created context per process (``get_context``,
  ``release_context``).
* :mod:`~gizmo_gym.render.camera` — ``Camera`` (pinhole, OpenCV convention, integer pixel centres) and
  ``OrthoCamera``.
* :mod:`~gizmo_gym.render.rgbd` — ``MeshInstance`` and ``render_rgbd`` (simulated RGB-D captures).
* :mod:`~gizmo_gym.render.observation` — ``ObservationRenderer``: every image of a GizmoAct observation,
  built from :mod:`~gizmo_gym.render.compose` (tile planning, CPU compositing),
  :mod:`~gizmo_gym.render.gl_passes` (its GL objects and passes) and :mod:`~gizmo_gym.render.canonical`
  (orthographic views resampled from per-axis G-buffers).
* :mod:`~gizmo_gym.render.tiling` — ``tile_images``: images in rows, as one picture.
* :mod:`~gizmo_gym.render.splat`, :mod:`~gizmo_gym.render.overlay`, :mod:`~gizmo_gym.render.shaders` —
  Morton order and the CPU point splat; box / gizmo / caption overlays; GLSL sources.

Imports only the core of ``gizmo_gym`` (errors, pose): nothing from ``tasks``, the env, ``expert``, ``trainers``
or ``upstream``.
"""

from gizmo_gym.render.camera import Camera, OrthoCamera, look_at_pose
from gizmo_gym.render.context import get_context, release_context, renderer_info
from gizmo_gym.render.observation import ORTHO_UP, PERMUTE_AXIS_VIEWS, RENDER_MODES, ObservationRenderer
from gizmo_gym.render.rgbd import MeshInstance, render_rgbd
from gizmo_gym.render.tiling import tile_images

__all__ = [
    "Camera",
    "OrthoCamera",
    "look_at_pose",
    "get_context",
    "release_context",
    "renderer_info",
    "MeshInstance",
    "render_rgbd",
    "ObservationRenderer",
    "ORTHO_UP",
    "PERMUTE_AXIS_VIEWS",
    "RENDER_MODES",
    "tile_images",
]

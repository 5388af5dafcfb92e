"""GizmoAct gym: align a 3D asset to an RGB-D capture by operating a 3D editor's gizmo.

``import gizmo_gym`` registers ``GizmoPlacement-v0`` with Gymnasium. Modules:
``pose`` (state, Eq. 5/6), ``actions`` (the one action grammar), ``metrics``, ``rewards`` (Eq. 7),
``render`` (moderngl/EGL observation), ``tasks`` (task format, generation, real captures), ``env``.
Nothing here imports ``expert``, ``trainers`` or ``upstream``.
"""

from gizmo_gym.errors import ActionError, GizmoError, PoseError, RenderError, TaskError

__version__ = "0.1.0"

__all__ = ["ActionError", "GizmoError", "PoseError", "RenderError", "TaskError", "__version__"]

import gymnasium as _gym

if "GizmoPlacement-v0" not in _gym.registry:
    # The env truncates at its own max_turns; no TimeLimit wrapper.
    _gym.register(id="GizmoPlacement-v0", entry_point="gizmo_gym.env:GizmoPlacementEnv")

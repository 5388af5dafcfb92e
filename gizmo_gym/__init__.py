"""GizmoAct gym: align a 3D asset to an RGB-D capture by operating a 3D editor's gizmo.

``import gizmo_gym`` registers ``GizmoPlacement-v0`` with Gymnasium. Modules:
``pose`` (state, Eq. 5/6), ``actions`` (the one action grammar), ``metrics``, ``rewards`` (Eq. 7),
``render`` (moderngl/EGL observation), ``tasks`` (task format, generation, real captures), ``env``,
``env_config`` (``EnvConfig``, ``make_env``: the env's options and the one way to build it, also offered
here as ``gizmo_gym.EnvConfig`` and ``gizmo_gym.make_env``).
Nothing here imports ``expert``, ``trainers`` or ``upstream``.
"""

from gizmo_gym.errors import ActionError, ConfigError, GizmoError, PoseError, RenderError, TaskError

__version__ = "0.1.0"

__all__ = ["ActionError", "ConfigError", "EnvConfig", "GizmoError", "PoseError", "RenderError", "TaskError",
           "make_env", "__version__"]

#: Names of the env layer offered at the top (``gizmo_gym.EnvConfig``, ``gizmo_gym.make_env``). They are
#: looked up by module name on first use, like the registration's entry point below: ``import gizmo_gym``
#: stays light and this core module holds no import of the env layer.
_LAZY = {"EnvConfig": "gizmo_gym.env_config", "make_env": "gizmo_gym.env_config"}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'gizmo_gym' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_LAZY))

import gymnasium as _gym

if "GizmoPlacement-v0" not in _gym.registry:
    # The env truncates at its own max_turns; no TimeLimit wrapper.
    _gym.register(id="GizmoPlacement-v0", entry_point="gizmo_gym.env:GizmoPlacementEnv")

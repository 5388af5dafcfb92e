"""Errors of the upstream adapter, all inside the project's hierarchy (``gizmo_gym.errors``).

``CaptureError`` is a ``TaskError``: a capture is the raw material of a task, so code that already
catches ``TaskError`` keeps working. ``SceneGraphError`` covers a corrupt or inconsistent scene graph
file. ``RunConfigError`` is a driver config (YAML) with an unknown key or a bad value. Imports only ``gizmo_gym.errors``.
"""

from __future__ import annotations

from gizmo_gym.errors import TaskError

__all__ = ["CaptureError", "SceneGraphError", "RunConfigError"]


class CaptureError(TaskError):
    """A posed RGB-D capture (depths, intrinsics, poses, files) that is missing, malformed or inconsistent."""


class SceneGraphError(TaskError):
    """A scene graph, evidence bundle or scene file that is missing, corrupt or inconsistent."""


class RunConfigError(TaskError):
    """A driver configuration (``upstream.config``) with an unknown key, a wrong type or an out-of-range value."""

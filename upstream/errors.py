"""Errors of the upstream adapter, all inside the project's one error tree (``gizmo_gym.errors``).

``CaptureError`` is a ``TaskError``: a capture is the raw material of a task, so code that already
catches ``TaskError`` keeps working. ``SceneGraphError`` covers a corrupt or inconsistent scene graph
file. A driver config (YAML) with an unknown key or a bad value raises ``gizmo_gym.errors.ConfigError``;
``RunConfigError`` is the same class under its old name. Imports only ``gizmo_gym.errors``.
"""

from __future__ import annotations

from gizmo_gym.errors import ConfigError, TaskError

__all__ = ["CaptureError", "SceneGraphError", "RunConfigError"]


class CaptureError(TaskError):
    """A posed RGB-D capture (depths, intrinsics, poses, files) that is missing, malformed or inconsistent."""


class SceneGraphError(TaskError):
    """A scene graph, evidence bundle or scene file that is missing, corrupt or inconsistent."""


RunConfigError = ConfigError
"""The driver config's error (``upstream.config``): ``gizmo_gym.errors.ConfigError`` under its old name."""

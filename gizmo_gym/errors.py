"""The project's error hierarchy: every failure a user can cause has a named error and a message that
says what to fix. Imports nothing from the rest of the package."""


class GizmoError(Exception):
    """Base class of every error raised on purpose by this project."""


class ActionError(GizmoError, ValueError):
    """An action text that the grammar rejects, or a well-formed action the state cannot take.

    ``str(err)`` is a short reason, written to be shown to a model in the next observation.
    """


class PoseError(GizmoError, ValueError):
    """An invalid pose state or an update that would leave the documented bounds."""


class TaskError(GizmoError, ValueError):
    """A task file or task field that is missing, corrupt or inconsistent. The message names the field."""


class RenderError(GizmoError, RuntimeError):
    """The renderer cannot start (no EGL / OpenGL library) or was given unusable geometry."""

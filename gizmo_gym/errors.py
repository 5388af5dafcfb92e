"""The project's one error tree: every failure a user can cause has a named error and a message that
says what to fix. Imports nothing from the rest of the package.

::

    GizmoError                      every error raised on purpose (catch this to catch them all)
    ├── ConfigError (ValueError)    a run config, CLI value, env option or reset option that is not allowed
    ├── ActionError (ValueError)    an action text the grammar rejects (the env turns it into an invalid action)
    ├── PoseError (ValueError)      a pose state or update outside the documented bounds
    ├── TaskError (ValueError)      a task file or field that is missing, corrupt or inconsistent
    └── RenderError (RuntimeError)  the renderer cannot start, or got unusable geometry

User-input errors subclass ``ValueError`` too, so ``except ValueError`` keeps working. Errors of the upper
layers (``trainers``, ``expert``, ``upstream``) subclass one of these.
"""


class GizmoError(Exception):
    """Base class of every error raised on purpose by this project."""


class ConfigError(GizmoError, ValueError):
    """A run config, command-line value, env option or reset option that is missing, unreadable, or has an
    unknown key or a value outside what is allowed. The message names the file (if any), the field and the
    allowed values."""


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

"""The one moderngl context of a process, on headless EGL.

Rendering runs on ``moderngl.create_standalone_context(backend="egl")``: Mesa llvmpipe on a CPU machine,
the GPU vendor's EGL driver where one is installed. The context is created on first use, reused by every
renderer of the process (across resets and episodes), and released by :func:`release_context`. A fork
(e.g. a Gymnasium ``AsyncVectorEnv`` worker) gets its own context: a context inherited from the parent
process is dropped, never used.

Objects built on the context (programs, framebuffers) are cached per context in :func:`context_cache`;
that cache is emptied when the context is released, and :func:`context_generation` lets long-lived
owners (``ObservationRenderer``) notice that their GPU objects must be rebuilt.

Imports moderngl lazily so that ``import gizmo_gym.render`` works without a GL stack.
"""

from __future__ import annotations

import ctypes.util
import os
import threading
from typing import Any

from gizmo_gym.errors import RenderError

__all__ = ["get_context", "release_context", "context_generation", "context_cache", "renderer_info"]

_lock = threading.RLock()
_ctx: Any = None
_ctx_pid: int | None = None
_generation = 0
_cache: dict[str, Any] = {}

#: GL version the shaders need (3.3 core is enough; llvmpipe offers 4.5).
_REQUIRE = 330


def _egl_missing_message(exc: BaseException) -> str:
    missing = [name for name in ("EGL", "GL") if ctypes.util.find_library(name) is None]
    hint = (
        "install the Mesa EGL/GL libraries, e.g. `apt-get install libegl1 libgl1 libgl1-mesa-dri` "
        "(Debian/Ubuntu) or `dnf install mesa-libEGL mesa-dri-drivers` (Fedora); on a GPU machine the "
        "vendor driver's libEGL (e.g. libnvidia-egl) works too"
    )
    lib_text = f"missing system library {', '.join('lib' + m for m in missing)}; " if missing else ""
    return f"cannot create a headless OpenGL context through EGL ({lib_text}{type(exc).__name__}: {exc}); {hint}"


def get_context():
    """The process-wide moderngl context (created on the first call, then reused).

    Returns:
        moderngl.Context: an EGL standalone context, OpenGL >= 3.3 core.

    Raises:
        RenderError: when moderngl or EGL/Mesa is unavailable; the message names the missing library.

    Example:
        >>> ctx = get_context()
        >>> ctx is get_context()
        True
    """
    global _ctx, _ctx_pid, _generation
    with _lock:
        if _ctx is not None and _ctx_pid == os.getpid():
            return _ctx
        if _ctx is not None:  # inherited through fork: unusable here, and creating another one hangs
            # inside Mesa (the parent's driver threads do not exist in the child). Fail loudly instead.
            raise RenderError(
                "this process was forked from one that already had an OpenGL context, and Mesa cannot start "
                "a new one after fork; start worker processes with 'spawn' (e.g. gymnasium.make_vec(..., "
                "vectorization_mode='async', vector_kwargs={'context': 'spawn'})) or create the vector env "
                "before rendering anything in the parent"
            )
        try:
            import moderngl
        except ImportError as exc:  # pragma: no cover - moderngl is a hard dependency
            raise RenderError(f"moderngl is not installed ({exc}); `pip install moderngl`") from exc
        try:
            ctx = moderngl.create_standalone_context(backend="egl", require=_REQUIRE)
        except Exception as exc:  # moderngl raises plain Exception for loader failures
            raise RenderError(_egl_missing_message(exc)) from exc
        _ctx, _ctx_pid = ctx, os.getpid()
        _generation += 1
        return ctx


def release_context() -> None:
    """Release the process's context and everything cached on it. The next use creates a fresh one."""
    global _ctx, _ctx_pid, _generation
    with _lock:
        ctx, pid = _ctx, _ctx_pid
        _ctx, _ctx_pid = None, None
        for obj in list(_cache.values()):
            for item in obj.values() if isinstance(obj, dict) else (obj,):
                release = getattr(item, "release", None)
                if release is not None and pid == os.getpid():
                    try:
                        release()
                    except Exception:  # already gone with the context; nothing to do
                        pass
        _cache.clear()
        _generation += 1
        if ctx is not None and pid == os.getpid():
            ctx.release()


def context_generation() -> int:
    """A counter that changes whenever the context is created or released (GPU objects go stale)."""
    return _generation


def context_cache() -> dict[str, Any]:
    """A dict living as long as the current context, for compiled programs and framebuffers."""
    get_context()
    return _cache


def renderer_info() -> dict[str, str]:
    """``GL_RENDERER`` / ``GL_VERSION`` / ``GL_VENDOR`` of the current context (e.g. llvmpipe)."""
    info = get_context().info
    return {k: str(info.get(k, "")) for k in ("GL_RENDERER", "GL_VERSION", "GL_VENDOR")}

"""Process pools that fail instead of hanging: ``run_in_processes(fn, jobs, workers, setup=..., setup_args=...)``.

``multiprocessing.Pool`` replaces a worker that dies, so a worker setup that raises (a bad policy name, a
missing library) or a worker killed by the OS makes the pool respawn workers forever while the parent waits.
Here:

- the worker setup runs guarded: an exception it raises is kept and raised again, unchanged (same type and
  message, so a ``GizmoError`` stays a one-line CLI error), by the first job that worker is given, and so in
  the parent;
- a worker that dies (``os._exit``, a signal, out of memory, a crash in native code) breaks the pool
  (``concurrent.futures`` marks it broken), and the parent raises ``WorkerDied``;
- on any error the jobs not yet started are cancelled.

Workers are started with ``spawn`` (fresh interpreters: no inherited GL or BLAS state), so ``fn`` and
``setup`` must be importable module-level functions. Imports only the standard library.

``run_in_ray(fn, jobs, address, ...)`` runs the same jobs as Ray tasks (one CPU each; ``ray`` imported only
there): each Ray worker is its own process (its own GL context), ``setup`` runs once per worker process and
run, and an error in a task is raised again in the driver as one line naming the job (``label(job)``).
"""

from __future__ import annotations

import functools
import multiprocessing as mp
import sys
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from typing import Callable, Iterable, Iterator

__all__ = ["run_in_processes", "run_in_ray", "WorkerDied"]


class WorkerDied(RuntimeError):
    """A worker process ended abruptly (killed, out of memory, or crashed in native code)."""


_SETUP_ERROR: list[BaseException] = []  # per worker process: what its setup raised


def _guarded_setup(setup: Callable, args: tuple) -> None:
    try:
        setup(*args)
    except Exception as e:  # raised again by this worker's first job, in the parent
        _SETUP_ERROR.append(e)


def _guarded_call(fn: Callable, job):
    if _SETUP_ERROR:
        raise _SETUP_ERROR[0]
    return fn(job)


def run_in_processes(fn: Callable, jobs: Iterable, workers: int, *, setup: Callable | None = None,
                     setup_args: tuple = (), ordered: bool = True) -> Iterator:
    """Yield ``fn(job)`` for every job, computed in ``workers`` spawned processes.

    Args:
        fn: importable function of one job.
        jobs: the jobs (each pickled to a worker).
        workers: process count (>= 1).
        setup: importable function run once in each worker before its first job (``setup(*setup_args)``).
        setup_args: its arguments.
        ordered: yield results in job order; otherwise as they finish.

    Raises:
        The exception that ``setup`` or ``fn`` raised in a worker (same type and message).
        WorkerDied: a worker process ended abruptly.
    """
    jobs = list(jobs)
    if not jobs:
        return
    ex = ProcessPoolExecutor(max_workers=max(1, min(workers, len(jobs))), mp_context=mp.get_context("spawn"),
                             initializer=_guarded_setup if setup else None, initargs=(setup, tuple(setup_args)) if setup else ())
    call = functools.partial(_guarded_call, fn)
    try:
        futures = [ex.submit(call, job) for job in jobs]
        for f in futures if ordered else as_completed(futures):
            try:
                yield f.result()
            except BrokenProcessPool as e:
                raise WorkerDied(f"a worker process ended abruptly (killed, out of memory, or crashed in native code) "
                                 f"while running {getattr(fn, '__qualname__', fn)}; run with one worker to see the "
                                 "error in this process") from e
    finally:
        ex.shutdown(wait=True, cancel_futures=True)



# --------------------------------------------------------------------------------------------------
# Ray: the same jobs as Ray tasks

_RAY_SETUP: dict = {}  # per Ray worker process: {"token": the run whose setup ran here, "error": what it raised}


def _ray_call(token: str, fn: Callable, setup: Callable | None, setup_args: tuple, job):
    """A Ray task's body: ``setup(*setup_args)`` once per worker process and run (``token``), then ``fn(job)``."""
    if setup is not None:
        if _RAY_SETUP.get("token") != token:
            _RAY_SETUP.clear()
            _RAY_SETUP["token"] = token
            try:
                setup(*setup_args)
            except Exception as e:  # raised again by every job of this run given to this worker
                _RAY_SETUP["error"] = e
        if "error" in _RAY_SETUP:
            raise _RAY_SETUP["error"]
    return fn(job)


def _importable(fn: Callable) -> Callable:
    """``fn`` itself, or for a function of ``__main__`` run as ``python -m pkg.mod`` the same function of
    ``pkg.mod``: Ray would pickle a ``__main__`` function by value, with a fresh copy of its module globals
    (per-process caches such as an env) in every task."""
    import importlib

    if getattr(fn, "__module__", None) != "__main__":
        return fn
    spec = getattr(sys.modules["__main__"], "__spec__", None)
    if spec is None or not spec.name or spec.name == "__main__":
        return fn
    return getattr(importlib.import_module(spec.name), fn.__name__, fn)


def _one_line(label: str, cause: BaseException) -> BaseException:
    """``cause`` again, its message prefixed with ``label`` (same type, so a CLI's one-line handling still
    applies); ``cause`` itself if its type cannot be built from one message."""
    text = f"{label}: {' '.join(str(cause).split()) or type(cause).__name__}"
    try:
        new = type(cause)(text)
    except Exception:
        return cause
    return new if str(new) == text else cause


RAY_PROBE_TIMEOUT_S = 5.0
"""Seconds :func:`run_in_ray` waits for a ``HOST:PORT`` Ray address to accept a TCP connection before it calls
``ray.init``, which retries an unreachable address without end."""


def _probe_ray_address(address: str) -> None:
    """Raise ``ConfigError`` when ``address`` is ``HOST:PORT`` and nothing accepts a connection there within
    :data:`RAY_PROBE_TIMEOUT_S` (``local``, ``auto`` and ``ray://`` addresses are left to Ray)."""
    import socket

    from gizmo_gym.errors import ConfigError

    host, sep, port = address.rpartition(":")
    if not sep or "://" in address or not port.isdigit():
        return
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=RAY_PROBE_TIMEOUT_S).close()
    except OSError as e:
        raise ConfigError(f"--ray {address}: no Ray cluster answers there ({e.strerror or type(e).__name__}); start "
                          f"one with `ray start --head --port={port}` or give its head's address") from None


def run_in_ray(fn: Callable, jobs: Iterable, address: str, *, setup: Callable | None = None, setup_args: tuple = (),
               ordered: bool = True, label: Callable | None = None) -> Iterator:
    """Yield ``fn(job)`` for every job, each computed in a Ray task (one CPU) on the cluster at ``address``.

    Ray is started with ``ray.init(address=address)`` (``"local"``: a new local instance with this machine's
    CPUs; ``"auto"``: the cluster this machine belongs to; or ``HOST:PORT``) and shut down afterwards, unless
    it is already initialised in this process (then that instance is used and left running). Tasks are not
    retried, and not cancelled when the caller stops early or a job fails (a Ray started here is shut down;
    on a joined cluster the rest run to their end). ``fn`` and ``setup`` must be importable on the workers (the
    package installed there; paths in the jobs must name the same files on every node).

    Args:
        fn, jobs, setup, setup_args, ordered: as for :func:`run_in_processes`; ``setup`` runs once in each
            Ray worker process that is given a job of this call.
        address: the Ray address.
        label: names a job in error messages (default ``job N``, its position).

    Raises:
        The exception that ``setup`` or ``fn`` raised in a task: same type, message prefixed with the job's
            label (the remote traceback chained to it).
        WorkerDied: a Ray worker died or the task could not run (its label named).
        ConfigError: ``ray`` is not installed, or no cluster answers at ``address`` (a ``HOST:PORT`` that accepts
            no connection within :data:`RAY_PROBE_TIMEOUT_S`, or ``auto`` with none running).
    """
    from gizmo_gym.errors import ConfigError

    jobs = list(jobs)
    if not jobs:
        return
    try:
        import ray
        from ray.exceptions import RayError, RayTaskError
    except ImportError:
        raise ConfigError("--ray: the Ray backend needs the ray package (pip install 'gizmo-gym[ray]')") from None
    import uuid

    started = not ray.is_initialized()
    if started:
        _probe_ray_address(address)
        try:
            ray.init(address=address, **({"include_dashboard": False} if address == "local" else {}),
                     logging_level="WARNING")
        except ConnectionError as e:  # e.g. "auto" with no cluster on this machine
            raise ConfigError(f"--ray {address}: {' '.join(str(e).split())}") from None
    task = ray.remote(_ray_call).options(num_cpus=1, max_retries=0)
    try:
        token, body = uuid.uuid4().hex, _importable(fn)
        init = _importable(setup) if setup is not None else None
        args_ref = ray.put(tuple(setup_args))
        refs = {task.remote(token, body, init, args_ref, job): (i, job) for i, job in enumerate(jobs)}
        pending = list(refs)
        while pending:
            if ordered:
                ref = pending.pop(0)
            else:
                (ref,), pending = ray.wait(pending, num_returns=1)
            i, job = refs[ref]
            what = label(job) if label is not None else f"job {i}"
            try:
                yield ray.get(ref)
            except RayTaskError as e:
                raise _one_line(what, e.cause) from e
            except RayError as e:
                raise WorkerDied(f"{what}: the Ray task did not finish ({type(e).__name__}: "
                                 f"{' '.join(str(e).split())[:300]})") from e
    finally:
        # No ray.cancel on the tasks still out: a cancel that races a task's own completion aborts the driver
        # process in Ray's core worker ("Check failed: it != submissible_tasks_.end()", ray-project/ray#54846;
        # seen here in CI with ray 2.61). A Ray started here is shut down, which ends its workers; on a cluster
        # joined here the remaining tasks run to their end and their results are dropped.
        if started:
            ray.shutdown()

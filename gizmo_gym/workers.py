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
"""

from __future__ import annotations

import functools
import multiprocessing as mp
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from typing import Callable, Iterable, Iterator

__all__ = ["run_in_processes", "WorkerDied"]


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


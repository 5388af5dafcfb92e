"""Worker pools fail instead of hanging (``gizmo_gym.workers``), seen from the CLIs that use them:
``python -m gizmo_gym.tasks generate --workers 2`` and ``python -m trainers.evaluate --workers 2``.

With ``multiprocessing.Pool`` a worker setup that raises, or a worker that dies, is respawned forever and the
parent waits for ever. Each case runs in its own process group with a timeout, so a hang fails the test (and
is killed) instead of blocking the suite."""

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from gizmo_gym.tasks.format import save_task, task_path

from .conftest import make_small_task

ROOT = Path(__file__).resolve().parents[2]
TINY = str(ROOT / "configs" / "tasks" / "tiny.yaml")
HANG_S = 90  # a fixed run takes a few seconds (two spawned interpreters); a hang is cut here

CRASHING = '''
import os

def raise_in_setup():
    raise RuntimeError("worker setup failed on purpose")

def die_in_setup():
    os._exit(3)
'''


def _run(args: list[str], tmp_path: Path, prelude: str = "") -> subprocess.CompletedProcess:
    """Run ``python -c`` (``prelude`` then the CLI ``args``) in a new process group; fail (and kill the group) on a hang."""
    (tmp_path / "crashing.py").write_text(CRASHING)
    module, _, cli = args[0].rpartition(":")
    code = (f"import sys; sys.path.insert(0, {str(tmp_path)!r})\n{prelude}\n"
            f"from {module} import {cli}\nsys.exit({cli}({args[1:]!r}))\n")
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
    proc = subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True)
    try:
        out, err = proc.communicate(timeout=HANG_S)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)  # the CLI and the workers it spawned
        proc.communicate()
        pytest.fail(f"{args[0]} still running after {HANG_S} s: the pool hangs")
    return subprocess.CompletedProcess(args, proc.returncode, out, err)


@pytest.mark.parametrize("setup,expect", [
    ("raise_in_setup", "RuntimeError: worker setup failed on purpose"),
    ("die_in_setup", "WorkerDied: a worker process ended abruptly (killed, out of memory, or crashed in native code) "
                     "while running generate_block; run with one worker to see the error in this process"),
])
def test_generate_stops_when_a_worker_setup_fails(tmp_path, setup, expect):
    out = tmp_path / "out"
    # the CLI's worker setup, replaced by one that fails in every spawned worker
    prelude = f"import crashing, gizmo_gym.tasks.generate as g; g.worker_init = crashing.{setup}"
    r = _run(["gizmo_gym.tasks.__main__:main", "generate", "--config", TINY, "--num", "4", "--out", str(out),
              "--workers", "2", "--no-progress"], tmp_path, prelude)
    assert r.returncode == 1, r.stderr
    assert expect in r.stderr
    assert not list(out.glob("*.task.npz"))


def test_evaluate_with_an_unknown_policy_and_two_workers_is_a_one_line_error(tmp_path):
    # the policy is made in each worker's setup: an unknown name raised there, in every worker
    tasks = tmp_path / "tasks"
    for i in range(2):
        t = make_small_task(f"unit-{i:07d}")
        save_task(t, task_path(tasks, t.task_id))
    r = _run(["trainers.evaluate:main", "--policy", "no-such-policy", "--tasks", str(tasks), "--workers", "2",
              "--initializer", "stored", "--no-progress", "--no-report", "--out", str(tmp_path / "eval")], tmp_path)
    assert r.returncode == 2, r.stderr
    assert r.stderr.startswith("error: unknown policy 'no-such-policy'; expected one of ") and r.stderr.count("\n") == 1
    assert not (tmp_path / "eval" / "results.json").exists()

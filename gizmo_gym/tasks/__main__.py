"""Command line of the task package.

    python -m gizmo_gym.tasks generate --config configs/tasks/<name>.yaml --num N --out DIR [--workers W]
                                       [--start S] [--shard I/N] [--no-progress]
    python -m gizmo_gym.tasks stats DIR [--json FILE] [--limit N]
    python -m gizmo_gym.tasks ycbv --out DIR [--root ROOT] [--initializer NAME] [--seed S]

``generate`` writes ``DIR/<name>-<seed:07d>.task.npz`` for seeds ``S .. S+N-1`` (task i is the same whatever
the worker count: each depends only on the config and its seed). Seeds are dealt to workers in blocks of
``targets_per_scene`` so that a scene is built once. It is resumable: existing task files are skipped (they
are written atomically) and ``DIR/generation.json`` records the config fingerprint, which must match.
``--shard I/N`` (``gizmo_gym.sharding``) keeps only the blocks ``b`` with ``b % N == I``, for spreading over
machines. Workers are spawned processes (``gizmo_gym.workers``): a worker that fails, in its setup or in a
task, stops the run with that error instead of hanging.

Errors a user can fix (a bad flag, config, task file or output directory) print one line ``error: ...`` and
exit with status 2, no traceback.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

from gizmo_gym.errors import GizmoError, TaskError
from gizmo_gym.sharding import parse_shard


def cmd_generate(a) -> int:
    from tqdm import tqdm

    from gizmo_gym.tasks.format import task_path
    from gizmo_gym.tasks.generate import TaskGenConfig, generate_block, worker_init

    shard = parse_shard(a.shard, field="--shard")
    cfg = TaskGenConfig.from_yaml(a.config)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    manifest = out / "generation.json"
    info = {"config": cfg.to_dict(), "fingerprint": cfg.fingerprint()}
    if manifest.is_file():
        try:
            old = json.loads(manifest.read_text())
        except (ValueError, UnicodeDecodeError) as e:
            raise TaskError(f"{manifest}: not a generation record (invalid JSON: {e}); use a new --out") from None
        if not isinstance(old, dict) or not isinstance(old.get("fingerprint"), str):
            raise TaskError(f"{manifest}: fingerprint: expected a JSON object with a fingerprint string; use a new --out")
        if old.get("fingerprint") != info["fingerprint"]:
            raise TaskError(f"config: {out} was generated with another config (fingerprint {old.get('fingerprint')}); use a new --out")
    else:
        manifest.write_text(json.dumps(info, indent=1))
    block = cfg.targets_per_scene
    seeds = range(a.start, a.start + a.num)
    blocks: dict[int, list[int]] = {}
    for s in seeds:
        b = s // block
        if shard.owns(b) and not task_path(out, f"{cfg.name}-{s:07d}").is_file():
            blocks.setdefault(b, []).append(s)
    todo = sum(len(v) for v in blocks.values())
    total = sum(1 for s in seeds if shard.owns(s // block))
    print(f"generate: {todo} of {total} tasks to do ({total - todo} already there), {a.workers} worker(s), out={out}", file=sys.stderr)
    jobs = [(cfg.to_dict(), str(out), v) for _, v in sorted(blocks.items())]
    t0 = time.perf_counter()
    bar = tqdm(total=todo, unit="task", disable=a.no_progress, file=sys.stderr)
    if a.workers <= 1:
        for job in jobs:
            bar.update(len(generate_block(job)))
    else:
        from gizmo_gym.workers import run_in_processes

        os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # inherited by the spawned workers
        for res in run_in_processes(generate_block, jobs, a.workers, setup=worker_init, ordered=False):
            bar.update(len(res))
    bar.close()
    dt = time.perf_counter() - t0
    print(f"generate: {todo} tasks in {dt:.1f} s ({dt / max(todo, 1):.3f} s/task wall)", file=sys.stderr)
    return 0


def cmd_stats(a) -> int:
    from gizmo_gym.tasks.format import TaskSet
    from gizmo_gym.tasks.stats import format_statistics, set_statistics

    ts = TaskSet(a.dir)
    if len(ts) == 0:
        raise TaskError(f"directory: no task files under {a.dir}")
    n = len(ts) if a.limit is None else min(a.limit, len(ts))
    stats = set_statistics((ts[i] for i in range(n)), seed=a.seed)
    print(format_statistics(stats))
    if a.json:
        Path(a.json).write_text(json.dumps(stats, indent=1))
    return 0


def cmd_ycbv(a) -> int:
    from gizmo_gym.tasks.format import save_task, task_path
    from gizmo_gym.tasks.real import load_ycbv_tasks

    tasks = load_ycbv_tasks(a.root, initializer=a.initializer, seed=a.seed)
    for t in tasks:
        save_task(t, task_path(a.out, t.task_id))
    print(f"ycbv: wrote {len(tasks)} tasks to {a.out}", file=sys.stderr)
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m gizmo_gym.tasks", description="GizmoAct task generation and statistics")
    sub = p.add_subparsers(dest="cmd", required=True)
    g = sub.add_parser("generate", help="generate synthetic tasks from a config")
    g.add_argument("--config", required=True, help="YAML file of a TaskGenConfig (configs/tasks/*.yaml)")
    g.add_argument("--num", type=int, required=True, help="number of tasks (seeds start .. start+num-1)")
    g.add_argument("--out", required=True, help="output directory (resumable)")
    g.add_argument("--start", type=int, default=0, help="first seed")
    g.add_argument("--workers", type=int, default=max(1, (os.cpu_count() or 1)), help="worker processes")
    g.add_argument("--shard", default=None, help="I/N: generate only shard I of N (blocks of one scene)")
    g.add_argument("--no-progress", action="store_true", help="no progress bar")
    s = sub.add_parser("stats", help="initializer and mismatch statistics of a task set")
    s.add_argument("dir", help="directory of task files")
    s.add_argument("--json", default=None, help="also write the statistics as JSON here")
    s.add_argument("--limit", type=int, default=None, help="use only the first N tasks")
    s.add_argument("--seed", type=int, default=0, help="seed of the initializer draws")
    y = sub.add_parser("ycbv", help="write the real YCB-Video tasks (../shared/realdata/ycbv) as task files")
    y.add_argument("--out", required=True)
    y.add_argument("--root", default=None)
    y.add_argument("--initializer", default="boxer")
    y.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    for flag, attr, lo in (("--num", "num", 0), ("--start", "start", 0), ("--workers", "workers", 1), ("--limit", "limit", 1)):
        value = getattr(a, attr, None)
        if value is not None and value < lo:
            print(f"error: {flag}: expected an integer >= {lo}, got {value}", file=sys.stderr)
            return 2
    try:
        return {"generate": cmd_generate, "stats": cmd_stats, "ycbv": cmd_ycbv}[a.cmd](a)
    except (GizmoError, OSError) as e:  # OSError: an unwritable --out, a directory where a file should be, ...
        print("error: " + " ".join(str(e).split()), file=sys.stderr)  # one line, whatever the message holds
        return 2


if __name__ == "__main__":
    sys.exit(main())

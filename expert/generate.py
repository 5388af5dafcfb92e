"""Write SFT conversations by rolling the (optionally error-injecting) expert out in ``GizmoPlacement-v0``.

    python -m expert.generate --config configs/data/tiny.yaml --num 64 --out data/tiny [--workers 2]
                              [--shard I/N] [--ray ADDRESS|auto|local] [--overwrite] [--preview]

Output: ``OUT/data/shard-NNNNN.parquet`` (a Hugging Face ``datasets`` Parquet set in TRL's
vision-conversation format: ``messages`` with ``{"type": "image"}`` parts and a per-assistant-turn
``train`` flag, ``images``, plus metadata columns), ``OUT/manifest.json`` (the set's fingerprint, a record
of every finished shard, the last run's config and timings) and, with ``--preview``, ``OUT/preview.html``.
Load it with ``expert.generate.load_conversations(OUT)`` or
``datasets.load_dataset("parquet", data_dir=OUT + "/data")``.

Conversation ``i`` depends only on ``(seed, i)``: the same set comes out whatever the worker count or
sharding. A shard is written in its writer's own ``OUT/.tmp/`` directory and renamed when complete, so a
killed run leaves no half-written shard. Rerunning over ``OUT`` resumes it: the config's fingerprint must
match the manifest's (``expert.manifest``; else a one-line error names the differing fields), recorded shards
that pass their check are kept, and the missing, short or failing ones are written (the latter said on stderr).
User errors (config, a mismatched ``OUT``, a task source that cannot be read) are one line, exit status 2.

The parts: ``expert.data_config`` (``DataConfig``), ``expert.rollout`` (one conversation),
``expert.writer`` (Parquet shards), ``expert.manifest`` (fingerprint, shard records), ``expert.dataset``
(loading, preview); this module is the driver and CLI.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
import sys
import time
from pathlib import Path

from expert.data_config import DataConfig
from expert.dataset import load_conversations, write_preview
from expert.manifest import (MANIFEST, DatasetError, fingerprint, fingerprint_diff, manifest_lock, read_manifest,
                             shard_record, verify_shard, write_manifest)
from expert.rollout import rollout_conversation
from expert.writer import TEMP_DIR, clean_stale_temp, live_writers, new_temp_dir, shard_path, write_shard
from gizmo_gym.errors import ConfigError, TaskError
from gizmo_gym.sharding import Shard, shard_arg

__all__ = ["DataConfig", "DatasetError", "generate", "rollout_conversation", "load_conversations", "write_preview"]

# One env per worker process, rebuilt only when the env options change (building one costs a renderer).
_worker_env: tuple | None = None


def _env_for(cfg: DataConfig):
    global _worker_env
    from gizmo_gym.env_config import make_env

    if _worker_env is None or _worker_env[0] != cfg.env:
        if _worker_env is not None:
            _worker_env[1].close()
        _worker_env = (cfg.env, make_env(cfg.env))
    return _worker_env[1]


def _shard_range(cfg: DataConfig, shard: int) -> range:
    """Conversation indices of shard ``shard``."""
    return range(shard * cfg.shard_size, min(cfg.num, (shard + 1) * cfg.shard_size))


def _work_shard(args) -> tuple[int, dict, dict]:
    """Roll out and write one shard (runs in a worker process, or inline); returns (shard, record, seconds)."""
    cfg, shard, out, tmp_dir = args
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    import datasets as D

    D.disable_progress_bars()
    env = _env_for(cfg)
    timings: dict = {}
    rows = []
    convs = _shard_range(cfg, shard)
    for i in convs:
        rows.extend(rollout_conversation(env, cfg, i, timings))
    t = time.perf_counter()
    path = shard_path(out, shard)
    write_shard(rows, path, cfg.image_format, timings, tmp_dir=Path(tmp_dir))
    timings["write parquet"] = time.perf_counter() - t - timings.get("encode images", 0.0)
    return shard, shard_record(path, convs.start, convs.stop, len(rows)), timings


def _say(message: str) -> None:
    print(f"expert.generate: {message}", file=sys.stderr, flush=True)


def _open_set(cfg: DataConfig, out: Path, fp: dict, overwrite: bool, own_tmp: Path) -> dict:
    """Check what ``out`` holds against ``fp`` (under the manifest lock); start a new set if there is none,
    or if ``overwrite``. Returns the manifest."""
    man = read_manifest(out)
    data = out / "data"
    for f in sorted(data.glob("*.parquet.tmp")):  # left by a generator from before OUT/.tmp (it broke load_dataset)
        f.unlink()
        _say(f"removed {f}, a temporary file left by an older expert.generate")
    files = sorted(data.glob("shard-*.parquet"))
    problem = None
    if man is not None and not isinstance(man.get("fingerprint"), dict):
        problem = f"was written by an older expert.generate ({MANIFEST} has no fingerprint)"
    elif man is None and files:
        problem = f"data/ holds shard files but there is no {MANIFEST} (not written by this generator)"
    elif man is not None:
        diff = fingerprint_diff(man["fingerprint"], fp)
        if diff:
            problem = "holds a set written with a different config or generator (" + "; ".join(diff) + ")"
    if problem and not overwrite:
        raise DatasetError(f"{out}: {problem}; write to a new --out, or pass --overwrite to delete it and start over")
    if overwrite and (man is not None or files):
        busy = live_writers(out, exclude=own_tmp)
        if busy:
            raise DatasetError(f"{out}: another expert.generate is writing here ({', '.join(busy)} under {TEMP_DIR}/); "
                               "let it finish or stop it before --overwrite")
        for f in files + [out / MANIFEST, out / "preview.html"]:
            f.unlink(missing_ok=True)
        _say(f"--overwrite: deleted the set under {out} ({len(files)} shard files)")
        man = None
    if man is None:
        man = {"format": 1, "fingerprint": fp, "config": dataclasses.asdict(cfg), "shards": {}}
        write_manifest(out, man)
    man.setdefault("shards", {})
    return man


def _plan(cfg: DataConfig, spec: Shard, out: Path, man: dict) -> list[int]:
    """The shards of ``spec`` to write: missing ones, and existing ones that are unrecorded, too short for
    ``cfg.num`` or fail their check (each said on stderr)."""
    todo = []
    for s in range(-(-cfg.num // cfg.shard_size)):
        if not spec.owns(s):
            continue
        path, want = shard_path(out, s), _shard_range(cfg, s)
        rec = man["shards"].get(path.name)
        if not path.exists():
            todo.append(s)
            continue
        if rec is None:
            why = f"not recorded in {MANIFEST} (its writer stopped before recording it)"
        elif rec["start"] != want.start or rec["stop"] < want.stop:
            why = f"holds conversations {rec['start']}..{rec['stop'] - 1}, --num {cfg.num} needs {want.start}..{want.stop - 1}"
        else:
            try:
                verify_shard(path, rec)
                continue
            except DatasetError as e:
                why = str(e).removeprefix(f"{path}: ")
        _say(f"{path}: {why}; regenerating it")
        todo.append(s)
    return todo


def _record(out: Path, fp: dict, update) -> dict:
    """Apply ``update(manifest)`` to the manifest on disk under the lock; return it."""
    with manifest_lock(out):
        man = read_manifest(out)
        if man is None or man.get("fingerprint") != fp:
            raise DatasetError(f"{out}/{MANIFEST} was replaced by another run while this one was writing")
        update(man)
        write_manifest(out, man)
    return man


def generate(cfg: DataConfig, out: str | os.PathLike, *, shard_spec: tuple[int, int] = (0, 1), progress: bool = True,
             overwrite: bool = False, ray: str | None = None) -> dict:
    """Generate (or resume) the conversation set under ``out``; returns the manifest.

    Resuming keeps the shards of ``out`` that are recorded in its manifest and pass their check
    (``expert.manifest.verify_shard``) and writes the rest, so growing ``cfg.num`` adds exactly the missing
    conversations (a last shard that was short is rewritten). Shards that fail are regenerated, said on stderr.

    Args:
        cfg: the data config (validated here).
        out: the output directory.
        shard_spec: ``(I, N)`` (or a ``gizmo_gym.sharding.Shard``): write only the Parquet shards ``s`` with
            ``s % N == I``.
        progress: show a progress bar.
        overwrite: delete the set ``out`` holds (unless another generator is writing it) and start over.
        ray: a Ray address (``local``, ``auto``, ``HOST:PORT``): each shard is a Ray task
            (``gizmo_gym.workers.run_in_ray``; ``cfg.workers`` is not used), writing the same files. ``out`` must
            be the same directory on every Ray node.

    Returns:
        ``OUT/manifest.json``: ``fingerprint``, ``shards`` (one record per finished shard: conversation range,
        rows, bytes, SHA-256), ``conversations`` (recorded in all), ``config`` (of this run), ``num_shards``,
        ``shards_written_now``, ``conversations_now``, ``wall_s``, ``worker_seconds``, ``conversations_per_minute``.

    Raises:
        ConfigError: a config field outside its range, or a task source that cannot be read.
        DatasetError: ``out`` holds a set with another fingerprint (the message lists the differing fields), or
            something this generator did not write.
    """
    from tqdm import tqdm

    cfg.validate()
    spec = Shard(*shard_spec)
    out = Path(out)
    fp = fingerprint(cfg)  # reads the task source: a bad one fails before anything is written
    (out / "data").mkdir(parents=True, exist_ok=True)
    clean_stale_temp(out)
    tmp_dir = new_temp_dir(out)
    try:
        with manifest_lock(out):
            man = _open_set(cfg, out, fp, overwrite, tmp_dir)
        todo = _plan(cfg, spec, out, man)
        t0 = time.perf_counter()
        timings: dict = {}
        done_convs = 0
        bar = tqdm(total=sum(len(_shard_range(cfg, s)) for s in todo), unit="conv", disable=not progress, desc="expert.generate")
        jobs = [(cfg, s, str(out), str(tmp_dir)) for s in todo]

        def finished(result):
            nonlocal done_convs
            s, rec, t = result
            _record(out, fp, lambda m: m.setdefault("shards", {}).__setitem__(shard_path(out, s).name, rec))
            done_convs += rec["stop"] - rec["start"]
            bar.update(rec["stop"] - rec["start"])
            for k, v in t.items():
                timings[k] = timings.get(k, 0.0) + v

        if ray is not None:
            import expert.generate as mod  # the importable module's function, not __main__'s
            from gizmo_gym.workers import run_in_ray

            jobs = [(c, s, os.path.abspath(o), os.path.abspath(t)) for c, s, o, t in jobs]  # a Ray worker's cwd may differ
            for result in run_in_ray(mod._work_shard, jobs, ray, ordered=False,
                                     label=lambda job: f"shard {job[1]} ({shard_path(out, job[1])})"):
                finished(result)
        elif cfg.workers > 1 and len(jobs) > 1:
            from gizmo_gym.workers import run_in_processes

            for result in run_in_processes(_work_shard, jobs, cfg.workers, ordered=False):
                finished(result)
        else:
            for job in jobs:
                finished(_work_shard(job))
        bar.close()
        wall = time.perf_counter() - t0

        def summary(m):
            covered = set()
            for rec in m["shards"].values():
                covered.update(range(rec["start"], rec["stop"]))
            m.update({
                "config": dataclasses.asdict(cfg), "layout": cfg.env.layout(), "conversations": len(covered), "num_shards": -(-cfg.num // cfg.shard_size),
                "shards_written_now": len(todo), "conversations_now": done_convs, "wall_s": wall, "worker_seconds": timings,
                "conversations_per_minute": 60.0 * done_convs / wall if wall > 0 and done_convs else None,
            })

        return _record(out, fp, summary)
    finally:
        shutil.rmtree(tmp_dir, ignore_errors=True)


class _ArgumentParser(argparse.ArgumentParser):
    def error(self, message: str):
        """Every usage error is one line (no usage block), exit status 2."""
        message = " ".join(message.split())
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def _count(lo: int):
    """``argparse`` type: an integer >= ``lo``."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer >= {lo}, got {text!r}") from None
        if value < lo:
            raise argparse.ArgumentTypeError(f"expected an integer >= {lo}, got {value}")
        return value

    return parse


def main(argv: list[str] | None = None) -> int:
    ap = _ArgumentParser(prog="python -m expert.generate", description=__doc__.split("\n")[0])
    ap.add_argument("--config", required=True, help="configs/data/<name>.yaml")
    ap.add_argument("--out", required=True, help="output directory (resumed if it holds a set with the same fingerprint)")
    ap.add_argument("--num", type=_count(0), help="number of conversations (overrides the config)")
    ap.add_argument("--workers", type=_count(1), help="worker processes (overrides the config)")
    ap.add_argument("--shard", type=shard_arg, default=Shard(0, 1), help="I/N: write only shards with index %% N == I")
    ap.add_argument("--ray", metavar="ADDRESS", help="run the shards as Ray tasks on this cluster (auto, HOST:PORT, or "
                    "local: start a local instance); same files as a local run")
    ap.add_argument("--overwrite", action="store_true", help="delete the set under --out and start over")
    ap.add_argument("--preview", action="store_true", help="also write OUT/preview.html")
    ap.add_argument("--no-progress", action="store_true")
    a = ap.parse_args(argv)
    try:
        cfg = DataConfig.from_yaml(a.config)
        if a.num is not None:
            cfg.num = a.num
        if a.workers is not None:
            cfg.workers = a.workers
        man = generate(cfg, a.out, shard_spec=a.shard, progress=not a.no_progress, overwrite=a.overwrite, ray=a.ray)
        print(json.dumps({k: man[k] for k in ("conversations_now", "wall_s", "conversations_per_minute", "worker_seconds")}, indent=2))
        if a.preview:
            print("preview:", write_preview(load_conversations(a.out), Path(a.out) / "preview.html"))
    except (ConfigError, TaskError, DatasetError, OSError) as e:  # user errors: one line, exit status 2
        ap.exit(2, f"{ap.prog}: error: {' '.join(str(e).split())}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())

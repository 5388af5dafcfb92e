"""Write SFT conversations by rolling the (optionally error-injecting) expert out in ``GizmoPlacement-v0``.

    python -m expert.generate --config configs/data/tiny.yaml --num 64 --out data/tiny [--workers 2]
                              [--shard I/N] [--preview]

Output: ``OUT/data/shard-NNNNN.parquet`` (a Hugging Face ``datasets`` Parquet set in TRL's
vision-conversation format: ``messages`` with ``{"type": "image"}`` parts and a per-assistant-turn
``train`` flag, ``images``, plus metadata columns), ``OUT/manifest.json`` (config, counts, timings) and,
with ``--preview``, ``OUT/preview.html``. Load it with ``expert.generate.load_conversations(OUT)`` or
``datasets.load_dataset("parquet", data_dir=OUT + "/data")``.

Conversation ``i`` depends only on ``(seed, i)``: the same set comes out whatever the worker count or
sharding. A shard is written to a temporary file and renamed when complete, so a killed run leaves no
half-written shard; rerunning the same command skips the shards that exist.

The parts: ``expert.data_config`` (``DataConfig``), ``expert.rollout`` (one conversation),
``expert.writer`` (Parquet shards), ``expert.dataset`` (loading, preview); this module is the driver and CLI.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path

from expert.data_config import DataConfig
from expert.dataset import load_conversations, write_preview
from expert.rollout import rollout_conversation
from expert.writer import shard_path, write_shard
from gizmo_gym.errors import ConfigError
from gizmo_gym.sharding import Shard, shard_arg

__all__ = ["DataConfig", "generate", "rollout_conversation", "load_conversations", "write_preview"]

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


def _work_shard(args) -> tuple[int, int, dict]:
    """Roll out and write one shard (runs in a worker process, or inline); returns (shard, count, seconds)."""
    cfg, shard, out = args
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
    write_shard(rows, shard_path(out, shard), cfg.image_format, timings)
    timings["write parquet"] = time.perf_counter() - t - timings.get("encode images", 0.0)
    return shard, len(convs), timings


def generate(cfg: DataConfig, out: str | os.PathLike, *, shard_spec: tuple[int, int] = (0, 1), progress: bool = True) -> dict:
    """Generate (or resume) the conversation set under ``out``; returns the manifest.

    Args:
        cfg: the data config (validated here).
        out: the output directory; shards that exist are kept, ``.tmp`` leftovers deleted.
        shard_spec: ``(I, N)`` (or a ``gizmo_gym.sharding.Shard``): write only the Parquet shards ``s`` with
            ``s % N == I``.
        progress: show a progress bar.

    Returns:
        The manifest written to ``OUT/manifest.json``: ``config``, ``num_shards``, ``shards_written_now``,
        ``conversations_now``, ``wall_s``, ``worker_seconds``, ``conversations_per_minute``.

    Raises:
        ConfigError: a config field outside its range.
    """
    from tqdm import tqdm

    cfg.validate()
    spec = Shard(*shard_spec)
    out = Path(out)
    (out / "data").mkdir(parents=True, exist_ok=True)
    for tmp in (out / "data").glob("*.tmp"):
        tmp.unlink()  # leftovers of a killed run
    n_shards = -(-cfg.num // cfg.shard_size)
    todo = [s for s in range(n_shards) if spec.owns(s) and not shard_path(out, s).exists()]
    t0 = time.perf_counter()
    timings: dict = {}
    done_convs = 0
    bar = tqdm(total=sum(len(_shard_range(cfg, s)) for s in todo), unit="conv", disable=not progress, desc="expert.generate")
    jobs = [(cfg, s, str(out)) for s in todo]
    if cfg.workers > 1 and len(jobs) > 1:
        import multiprocessing as mp

        with mp.get_context("spawn").Pool(cfg.workers) as pool:
            results = pool.imap_unordered(_work_shard, jobs)
            for _, n, t in results:
                done_convs += n
                bar.update(n)
                for k, v in t.items():
                    timings[k] = timings.get(k, 0.0) + v
    else:
        for job in jobs:
            _, n, t = _work_shard(job)
            done_convs += n
            bar.update(n)
            for k, v in t.items():
                timings[k] = timings.get(k, 0.0) + v
    bar.close()
    wall = time.perf_counter() - t0
    manifest = {
        "config": dataclasses.asdict(cfg), "num_shards": n_shards, "shards_written_now": len(todo),
        "conversations_now": done_convs, "wall_s": wall, "worker_seconds": timings,
        "conversations_per_minute": 60.0 * done_convs / wall if wall > 0 and done_convs else None,
    }
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2, default=list))
    return manifest


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m expert.generate", description=__doc__.split("\n")[0])
    ap.add_argument("--config", required=True, help="configs/data/<name>.yaml")
    ap.add_argument("--out", required=True, help="output directory (resumed if it exists)")
    ap.add_argument("--num", type=int, help="number of conversations (overrides the config)")
    ap.add_argument("--workers", type=int, help="worker processes (overrides the config)")
    ap.add_argument("--shard", type=shard_arg, default=Shard(0, 1), help="I/N: write only shards with index %% N == I")
    ap.add_argument("--preview", action="store_true", help="also write OUT/preview.html")
    ap.add_argument("--no-progress", action="store_true")
    a = ap.parse_args(argv)
    try:
        cfg = DataConfig.from_yaml(a.config)
        if a.num is not None:
            cfg.num = a.num
        if a.workers is not None:
            cfg.workers = a.workers
        cfg.validate()
    except ConfigError as e:
        ap.error(str(e))
    man = generate(cfg, a.out, shard_spec=a.shard, progress=not a.no_progress)
    print(json.dumps({k: man[k] for k in ("conversations_now", "wall_s", "conversations_per_minute", "worker_seconds")}, indent=2))
    if a.preview:
        print("preview:", write_preview(load_conversations(a.out), Path(a.out) / "preview.html"))
    return 0


if __name__ == "__main__":
    sys.exit(main())

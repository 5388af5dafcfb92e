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
"""

from __future__ import annotations

import argparse
import base64
import dataclasses
import html
import io
import json
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

__all__ = ["DataConfig", "generate", "rollout_conversation", "load_conversations", "write_preview"]


@dataclass
class DataConfig:
    """Configuration of ``python -m expert.generate`` (YAML keys = field names).

    Attributes:
        task_config: path of a ``TaskGenConfig`` YAML (tasks generated per conversation); None = the
            env's embedded default.
        tasks: a directory of task files to draw from instead of generating (cycled in order).
        initializers: initial-pose distributions, cycled over conversations.
        num: number of conversations (``--num`` overrides).
        seed: master seed; conversation ``i`` uses seed ``seed * 1_000_003 + i``.
        max_turns, num_views, aux_views, ortho, image_size: env settings (see ``GizmoPlacementEnv``).
        inject: enable DART error injection.
        inject_prob, inject_max: injection probability per eligible turn and cap per trajectory.
        history: ``"full"`` (one multi-turn conversation per trajectory) or ``"none"`` (each turn its own
            example: current observation only, target = the full remaining correction or ``stop``).
        max_image_turns: keep images of only the last N turns in each conversation (None = all).
        shard_size: conversations per Parquet shard.
        image_format: ``"png"`` (lossless, compress level 1) or ``"jpeg"`` (quality 95, ~10x faster).
        workers: worker processes (``--workers`` overrides).
    """

    task_config: str | None = None
    tasks: str | None = None
    initializers: tuple[str, ...] = ("random", "boxer", "any6d", "sam3d")
    num: int = 64
    seed: int = 0
    max_turns: int = 12
    num_views: int = 1
    aux_views: int = 0
    ortho: bool = True
    image_size: int = 448
    inject: bool = True
    inject_prob: float = 0.35
    inject_max: int = 3
    history: str = "full"
    max_image_turns: int | None = None
    shard_size: int = 16
    image_format: str = "png"
    workers: int = 1

    @classmethod
    def from_yaml(cls, path: str | os.PathLike) -> "DataConfig":
        """Load and validate a config; unknown keys or mistyped values raise ``ConfigError``."""
        from gizmo_gym.config import load_config

        cfg = load_config(path, cls)
        cfg.validate()
        return cfg

    def validate(self) -> None:
        if self.history not in ("full", "none"):
            raise ValueError(f"history must be 'full' or 'none', got {self.history!r}")
        if self.image_format not in ("png", "jpeg"):
            raise ValueError(f"image_format must be 'png' or 'jpeg', got {self.image_format!r}")
        if self.shard_size < 1 or self.num < 0:
            raise ValueError("shard_size must be >= 1 and num >= 0")


def _conv_seed(cfg: DataConfig, i: int) -> int:
    return (cfg.seed * 1_000_003 + i) % (2**31 - 1)


def _make_env(cfg: DataConfig):
    from gizmo_gym.env import GizmoPlacementEnv

    return GizmoPlacementEnv(
        tasks=cfg.tasks, task_config=cfg.task_config, max_turns=cfg.max_turns, num_views=cfg.num_views,
        aux_views=cfg.aux_views, ortho=cfg.ortho, image_size=cfg.image_size,
    )


def _task_for(env, cfg: DataConfig, i: int):
    """Task of conversation ``i`` with its initializer, deterministic in (seed, i)."""
    from gizmo_gym import tasks as T

    init = cfg.initializers[i % len(cfg.initializers)]
    seed = _conv_seed(cfg, i)
    if cfg.tasks is not None:
        task = env._task_list[i % len(env._task_list)]
        return task.with_initial(T.initial_pose_for_task(task, init, np.random.default_rng(seed)), init)
    return T.generate_task(dataclasses.replace(env._gen_config, initializer=init), seed)


def rollout_conversation(env, cfg: DataConfig, i: int, timings: dict | None = None) -> list[dict]:
    """Roll conversation ``i`` out; returns its dataset rows (one, or one per turn with ``history: none``)."""
    from expert.inject import InjectingExpert, InjectionConfig
    from expert.policy import ExpertPolicy
    from gizmo_gym.actions import format_action
    from gizmo_gym.conversation import build_conversation

    t0 = time.perf_counter()
    task = _task_for(env, cfg, i)
    seed = _conv_seed(cfg, i)
    t1 = time.perf_counter()
    r0 = env.unwrapped.render_seconds
    obs, info = env.reset(seed=seed, options={"task": task})
    icfg = InjectionConfig(prob=cfg.inject_prob if cfg.inject else 0.0, max_per_trajectory=cfg.inject_max if cfg.inject else 0)
    policy = InjectingExpert(seed=seed, config=icfg)
    observations, actions, train, turn_metrics, injections, states = [obs], [], [], [info["metrics"]], [], [env.unwrapped.state]
    done = False
    while not done:
        text, injected, log = policy.act(env.unwrapped.state, task.target, info["turns_left"], task.symmetry)
        obs, reward, term, trunc, info = env.step(text)
        if not info["action"]["valid"]:  # the expert's text must always parse; fail loudly if not
            raise RuntimeError(f"expert emitted an invalid action {text!r}: {info['action']['reason']}")
        actions.append(text)
        train.append(not injected)
        turn_metrics.append(info["metrics"])
        states.append(env.unwrapped.state)
        if log:
            injections.append(log)
        done = term or trunc
        if not done:
            observations.append(obs)
    t2 = time.perf_counter()
    meta = {
        "task_id": task.task_id, "dataset": task.dataset, "initializer": task.initializer, "mismatch": task.mismatch,
        "category": task.category, "symmetric": bool(task.symmetry), "seed": seed, "index": i,
        "num_turns": len(actions), "final_reward": float(reward), "stopped": actions[-1] == "<stop>{}</stop>",
        "metrics": json.dumps(turn_metrics), "injections": json.dumps(injections), "actions": actions,
        "final_rotation_error_deg": turn_metrics[-1]["rotation_error_deg"], "final_add_sb_rel": turn_metrics[-1]["add_sb_rel"],
    }
    rows = []
    if cfg.history == "full":
        conv = build_conversation(observations, actions, train=train, max_image_turns=cfg.max_image_turns, as_pil=False)
        rows.append({**meta, "messages": conv["messages"], "images": conv["images"], "train": train})
    else:
        full = ExpertPolicy(seed=seed)
        for t, ob in enumerate(observations):
            st = states[t]
            upd = full.plan_update(st, _nearest(st, task), turns_left=1)  # everything at once
            from gizmo_gym.actions import Stop

            label = format_action(upd if upd is not None else Stop())
            conv = build_conversation([ob], [label], as_pil=False)
            rows.append({**meta, "turn": t, "messages": conv["messages"], "images": conv["images"], "train": [True]})
    t3 = time.perf_counter()
    if timings is not None:
        timings["task"] = timings.get("task", 0.0) + (t1 - t0)
        render = env.unwrapped.render_seconds - r0
        timings["render"] = timings.get("render", 0.0) + render
        timings["rollout (expert, metrics, parse)"] = timings.get("rollout (expert, metrics, parse)", 0.0) + (t2 - t1 - render)
        timings["convert"] = timings.get("convert", 0.0) + (t3 - t2)
    return rows


def _nearest(state, task):
    from expert.policy import nearest_symmetric_target

    return nearest_symmetric_target(state, task.target, task.symmetry)


def _encode(img: np.ndarray, fmt: str) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    if fmt == "png":
        Image.fromarray(img).save(buf, format="PNG", compress_level=1)
    else:
        Image.fromarray(img).save(buf, format="JPEG", quality=95)
    return buf.getvalue()


def _features():
    import datasets as D

    part = {"type": D.Value("string"), "text": D.Value("string")}
    msg = {"role": D.Value("string"), "content": D.List(part), "train": D.Value("bool")}
    return D.Features(
        {
            "messages": D.List(msg), "images": D.List(D.Image()), "train": D.List(D.Value("bool")),
            "task_id": D.Value("string"), "dataset": D.Value("string"), "initializer": D.Value("string"),
            "mismatch": D.Value("string"), "category": D.Value("string"), "symmetric": D.Value("bool"),
            "seed": D.Value("int64"), "index": D.Value("int64"), "turn": D.Value("int64"), "num_turns": D.Value("int64"),
            "final_reward": D.Value("float64"), "stopped": D.Value("bool"), "metrics": D.Value("string"),
            "injections": D.Value("string"), "actions": D.List(D.Value("string")),
            "final_rotation_error_deg": D.Value("float64"), "final_add_sb_rel": D.Value("float64"),
        }
    )


def _write_shard(rows: list[dict], path: Path, fmt: str, timings: dict | None = None) -> None:
    import datasets as D

    cols = {k: [] for k in _features()}
    t_enc = 0.0
    for r in rows:
        for k in cols:
            if k == "images":
                t = time.perf_counter()
                cols[k].append([{"bytes": _encode(np.asarray(im), fmt), "path": None} for im in r["images"]])
                t_enc += time.perf_counter() - t
            elif k == "messages":
                cols[k].append([{"role": m["role"], "content": [{"type": p["type"], "text": p.get("text")} for p in m["content"]], "train": m.get("train")} for m in r["messages"]])
            else:
                cols[k].append(r.get(k, -1 if k == "turn" else None))
    ds = D.Dataset.from_dict(cols, features=_features())
    tmp = path.with_suffix(".parquet.tmp")
    ds.to_parquet(str(tmp))
    os.replace(tmp, path)  # atomic: a shard file exists only when complete
    if timings is not None:
        timings["encode images"] = timings.get("encode images", 0.0) + t_enc


_WORKER_ENV = None


def _work_shard(args) -> tuple[int, int, dict]:
    cfg, shard, out = args
    global _WORKER_ENV
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    import datasets as D

    D.disable_progress_bars()
    if _WORKER_ENV is None:
        _WORKER_ENV = _make_env(cfg)
    timings: dict = {}
    rows = []
    lo, hi = shard * cfg.shard_size, min(cfg.num, (shard + 1) * cfg.shard_size)
    for i in range(lo, hi):
        rows.extend(rollout_conversation(_WORKER_ENV, cfg, i, timings))
    t = time.perf_counter()
    _write_shard(rows, Path(out) / "data" / f"shard-{shard:05d}.parquet", cfg.image_format, timings)
    timings["write parquet"] = time.perf_counter() - t - timings.get("encode images", 0.0)
    return shard, hi - lo, timings


def generate(cfg: DataConfig, out: str | os.PathLike, *, shard_spec: tuple[int, int] = (0, 1), progress: bool = True) -> dict:
    """Generate (or resume) the conversation set; returns the manifest."""
    from tqdm import tqdm

    cfg.validate()
    out = Path(out)
    (out / "data").mkdir(parents=True, exist_ok=True)
    for tmp in (out / "data").glob("*.tmp"):
        tmp.unlink()  # leftovers of a killed run
    n_shards = -(-cfg.num // cfg.shard_size)
    mine = [s for s in range(n_shards) if s % shard_spec[1] == shard_spec[0]]
    todo = [s for s in mine if not (out / "data" / f"shard-{s:05d}.parquet").exists()]
    t0 = time.perf_counter()
    timings: dict = {}
    done_convs = 0
    bar = tqdm(total=sum(min(cfg.num, (s + 1) * cfg.shard_size) - s * cfg.shard_size for s in todo), unit="conv", disable=not progress, desc="expert.generate")
    jobs = [(cfg, s, str(out)) for s in todo]
    if cfg.workers > 1 and len(jobs) > 1:
        import multiprocessing as mp

        with mp.get_context("spawn").Pool(cfg.workers) as pool:
            for _, n, t in pool.imap_unordered(_work_shard, jobs):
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


def load_conversations(out: str | os.PathLike):
    """The generated set as one ``datasets.Dataset`` (shards concatenated in order)."""
    import datasets as D

    files = sorted(str(p) for p in (Path(out) / "data").glob("shard-*.parquet"))
    if not files:
        raise FileNotFoundError(f"no shards under {out}/data")
    return D.load_dataset("parquet", data_files=files, split="train")


def write_preview(ds, path: str | os.PathLike, n: int = 3) -> Path:
    """An HTML page showing the first ``n`` conversations turn by turn (images, action, metrics)."""
    parts = ["<!doctype html><meta charset='utf-8'><title>GizmoAct conversations</title>",
             "<style>body{font-family:sans-serif;margin:1em}img{width:224px;margin:2px;border:1px solid #ccc}"
             ".turn{border-top:1px solid #ddd;padding:.5em 0}.inj{color:#b00}.act{font-family:monospace;background:#f4f4f4;padding:2px 4px}</style>",
             "<h1>GizmoAct expert conversations</h1>"]
    for r in range(min(n, len(ds))):
        row = ds[r]
        metrics = json.loads(row["metrics"])
        parts.append(f"<h2>{html.escape(row['task_id'])} — {html.escape(row['category'])} — initializer {row['initializer']}, mismatch {row['mismatch']}, reward {row['final_reward']:.3f}</h2>")
        img_i = 0
        turn = 0
        for m in row["messages"]:
            if m["role"] == "user":
                k = sum(1 for p in m["content"] if p["type"] == "image")
                text = next((p["text"] for p in m["content"] if p["type"] == "text"), "")
                parts.append(f"<div class='turn'><b>turn {turn + 1}</b><pre>{html.escape(text)}</pre>")
                for im in row["images"][img_i : img_i + k]:
                    buf = io.BytesIO()
                    im.save(buf, format="JPEG", quality=85)
                    parts.append(f"<img src='data:image/jpeg;base64,{base64.b64encode(buf.getvalue()).decode()}'>")
                img_i += k
            elif m["role"] == "assistant":
                cls = "" if m["train"] is not False else " inj"
                mm = metrics[turn + 1] if turn + 1 < len(metrics) else {}
                desc = ", ".join(f"{k}={v:.4g}" for k, v in mm.items())
                tag = " (injected error, train=false)" if cls else ""
                parts.append(f"<p class='{cls}'>action{tag}: <span class='act'>{html.escape(m['content'][0]['text'])}</span><br><small>after: {html.escape(desc)}</small></p></div>")
                turn += 1
    p = Path(path)
    p.write_text("\n".join(parts))
    return p


def _parse_shard(s: str) -> tuple[int, int]:
    i, n = s.split("/")
    i, n = int(i), int(n)
    if not 0 <= i < n:
        raise argparse.ArgumentTypeError(f"--shard I/N needs 0 <= I < N, got {s}")
    return i, n


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m expert.generate", description=__doc__.split("\n")[0])
    ap.add_argument("--config", required=True, help="configs/data/<name>.yaml")
    ap.add_argument("--out", required=True, help="output directory (resumed if it exists)")
    ap.add_argument("--num", type=int, help="number of conversations (overrides the config)")
    ap.add_argument("--workers", type=int, help="worker processes (overrides the config)")
    ap.add_argument("--shard", type=_parse_shard, default=(0, 1), help="I/N: write only shards with index %% N == I")
    ap.add_argument("--preview", action="store_true", help="also write OUT/preview.html")
    ap.add_argument("--no-progress", action="store_true")
    a = ap.parse_args(argv)
    cfg = DataConfig.from_yaml(a.config)
    if a.num is not None:
        cfg.num = a.num
    if a.workers is not None:
        cfg.workers = a.workers
    man = generate(cfg, a.out, shard_spec=a.shard, progress=not a.no_progress)
    print(json.dumps({k: man[k] for k in ("conversations_now", "wall_s", "conversations_per_minute", "worker_seconds")}, indent=2))
    if a.preview:
        print("preview:", write_preview(load_conversations(a.out), Path(a.out) / "preview.html"))
    return 0


if __name__ == "__main__":
    sys.exit(main())

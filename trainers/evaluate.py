"""``python -m trainers.evaluate``: score a policy on GizmoAct tasks with the paper's pose metrics (Sec. 3.2).

    python -m trainers.evaluate --policy NAME [--num N] [--tasks DIR|CONFIG | --real ycbv|DIR]
                                [--initializer I[,I...]] [--hard] [--workers K] [--shard I/N]
                                [--image-size S] [--num-views V] [--config configs/eval/X.yaml] --out DIR
    python -m trainers.evaluate --merge DIR [DIR ...] --out DIR        # shards -> one result
    python -m trainers.evaluate --combine DIR [DIR ...] --out FILE.md  # several policies -> one table

Policies: ``noop``, ``random``, ``expert``, ``icp``, ``icp-single`` (:mod:`trainers.baselines`) and
``hf:PATH`` (a transformers VLM checkpoint). Every task runs to the end (``stop``, an invalid action, or
the turn limit) from every requested initializer; the initial pose of task ``k`` under initializer ``j`` is
drawn with ``numpy.random.default_rng([seed, k, j])`` (``j`` = position in ``gizmo_gym.tasks.INITIALIZERS``),
the same draw as ``gizmo_gym.tasks.stats.initializer_statistics``, so the "before refinement" row equals
the task set's initializer statistics. Every metric comes from the env's ``evaluate`` (``info["metrics"]``).

Outputs in ``DIR``: ``results.json`` (one entry per initializer: the "before" and "after" rows overall and per
dataset, with the table's columns), ``results.md``, ``results.csv``, ``episodes.json`` (every episode: initial
and final pose, per-turn metrics and actions) and ``report.html`` (:mod:`trainers.report`).

Workers: episodes are grouped in blocks of :data:`BLOCK` consecutive tasks (a generated scene is shared by
consecutive seeds); blocks go to a process pool; results are put back in task order, and each episode
depends only on its (task, initializer, seed), so the output is identical whatever the worker count.
"""

from __future__ import annotations

import argparse
import csv
import json
import multiprocessing as mp
import os
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from gizmo_gym.errors import GizmoError, TaskError

__all__ = [
    "EvalConfig", "TaskSource", "run_episode", "evaluate", "summarize", "table_rows", "format_markdown",
    "write_outputs", "merge_results", "combine_markdown", "COLUMNS", "HARD_COLUMNS", "BLOCK", "main",
]

#: Consecutive tasks handed to one worker at a time.
BLOCK = 8
#: (key, header) of the results table, in order.
COLUMNS = (
    ("n", "n"), ("add_sb_m", "ADD-SB (m)"), ("add_sb_at_0.1", "@0.1"), ("add_sb_at_0.05", "@0.05"),
    ("add_sb_at_0.01", "@0.01"), ("iou_3d", "3D IoU"), ("giou_3d", "GIoU"), ("rot_err_deg", "rot. err. (°, asym.)"),
    ("rot_at_5", "Rot@5° (asym.)"), ("mean_turns", "turns"), ("stop_rate", "stop"), ("invalid_rate", "invalid"),
    ("mean_reward", "reward"),
)
#: The paper's Table 6 columns (hard subset).
HARD_COLUMNS = (
    ("n", "n"), ("add_sb_m", "ADD-SB (m)"), ("add_sb_at_0.05", "@0.05"), ("add_sb_at_0.01", "@0.01"),
    ("iou_3d", "3D IoU"), ("rot_err_deg", "rot. err. (°)"), ("rot_at_5", "Rot@5°"), ("mean_turns", "turns"),
)
_PERCENT = {"add_sb_at_0.1", "add_sb_at_0.05", "add_sb_at_0.01", "rot_at_5", "stop_rate", "invalid_rate"}


@dataclass
class EvalConfig:
    """Everything one evaluation run depends on (YAML: ``configs/eval/*.yaml``; CLI flags override it).

    Attributes:
        policy: ``noop``, ``random``, ``expert``, ``icp``, ``icp-single`` or ``hf:PATH``.
        tasks: a directory of task files, a task-generation YAML (``configs/tasks/*.yaml``), or None for the
            env's embedded default generator (``gizmo_gym.tasks.default_config()``).
        real: ``"ycbv"`` (the real YCB-Video frames in ``../shared/realdata/ycbv``) or a directory of real
            task files; replaces ``tasks``.
        num: number of tasks (the first ``num``; None = all of a directory, 20 generated).
        initializers: initial-pose distributions to evaluate from (``gizmo_gym.tasks.INITIALIZERS``), or
            ``["stored"]`` for each task's stored ``x0``.
        seed: seeds the initial poses (``[seed, k, j]``) and the policies (per episode).
        hard: keep only the paper's hard subset (Table 6): asymmetric objects whose initial pose has a
            rotation error above ``hard_rot_deg`` or an ADD-SB above ``hard_add_rel`` of the diameter.
        hard_rot_deg: rotation-error bound of the hard subset (degrees).
        hard_add_rel: ADD-SB / diameter bound of the hard subset.
        max_turns: turn budget (the paper's 12).
        num_views: main views (1-4).
        image_size: observation image size. Policies that do not look at images (noop, random, expert,
            icp) may use a small one for speed; the report re-renders its sample episodes at
            ``report_image_size``.
        invalid_action: the env's invalid-action policy (``terminate`` or ``reject``).
        workers: processes (1 = in this process).
        shard: ``"I/N"``: evaluate only blocks ``b`` with ``b % N == I``; merge shards with ``--merge``.
        report_samples: episodes shown turn by turn in the HTML report.
        report_image_size: image size of the report's re-rendered sample episodes.
        out: output directory.
    """

    policy: str = "noop"
    tasks: str | None = None
    real: str | None = None
    num: int | None = None
    initializers: list[str] = field(default_factory=lambda: ["random", "boxer", "any6d", "sam3d"])
    seed: int = 0
    hard: bool = False
    hard_rot_deg: float = 30.0
    hard_add_rel: float = 0.1
    max_turns: int = 12
    num_views: int = 1
    image_size: int = 448
    invalid_action: str = "terminate"
    workers: int = 1
    shard: str | None = None
    report_samples: int = 6
    report_image_size: int = 448
    out: str = "out/eval"

    def validate(self) -> None:
        """Raise ``GizmoError`` naming the first bad field."""
        from gizmo_gym.tasks import INITIALIZERS

        bad = [i for i in self.initializers if i not in (*INITIALIZERS, "stored")]
        if not self.initializers or bad:
            raise GizmoError(f"initializers: expected names from {list(INITIALIZERS)} or 'stored', got {self.initializers}")
        if self.num is not None and self.num < 1:
            raise GizmoError("num: must be >= 1")
        if self.workers < 1 or not 1 <= self.num_views <= 4 or self.max_turns < 1 or self.image_size < 32:
            raise GizmoError("workers >= 1, num_views 1..4, max_turns >= 1, image_size >= 32")
        _parse_shard(self.shard)

    @classmethod
    def from_yaml(cls, path: str | Path) -> "EvalConfig":
        """Load a config through ``gizmo_gym.config`` (unknown keys and mistyped values are rejected)."""
        from gizmo_gym.config import load_config

        return load_config(path, cls)


def _parse_shard(text: str | None) -> tuple[int, int]:
    if not text:
        return 0, 1
    try:
        i, n = (int(x) for x in str(text).split("/"))
    except ValueError:
        raise GizmoError(f"shard: expected I/N, got {text!r}") from None
    if not (n >= 1 and 0 <= i < n):
        raise GizmoError(f"shard: expected 0 <= I < N, got {text!r}")
    return i, n


# --------------------------------------------------------------------------------------------------
# tasks


class TaskSource:
    """Indexable tasks of a run, rebuilt cheaply in each worker from ``(tasks, real, num)``.

    Args:
        tasks: a task directory, a generation YAML, or None (embedded default generator).
        real: ``"ycbv"`` or a directory of real tasks (overrides ``tasks``).
        num: the first ``num`` tasks (None: all of a directory or of the real frames; 20 generated).
        seed: seed of the YCB-Video loader.
    """

    def __init__(self, tasks: str | None = None, real: str | None = None, num: int | None = None, seed: int = 0):
        from gizmo_gym import tasks as T

        self._list = None
        self._gen = None
        if real is not None:
            if real == "ycbv":
                from gizmo_gym.tasks.real import default_ycbv_root, load_ycbv_tasks

                root = default_ycbv_root()
                if not (root / "data").is_dir():
                    raise TaskError(f"real: no YCB-Video frames at {root}")
                self._list = load_ycbv_tasks(root, seed=seed)
            else:
                self._list = T.TaskSet(real)
            self.name = f"real:{real}"
        elif tasks is not None and Path(tasks).is_dir():
            self._list = T.TaskSet(tasks)
            self.name = str(tasks)
        elif tasks is not None:
            self._gen = T.TaskGenConfig.from_yaml(tasks)
            self.name = f"generated:{tasks}"
        else:
            self._gen = T.default_config()
            self.name = "generated:default"
        if self._list is not None:
            n = len(self._list)
            if n == 0:
                raise TaskError(f"tasks: no task files in {tasks or real}")
            self.num = n if num is None else min(int(num), n)
        else:
            self.num = 20 if num is None else int(num)

    def __len__(self) -> int:
        return self.num

    def __getitem__(self, k: int):
        if not 0 <= k < self.num:
            raise IndexError(k)
        if self._list is not None:
            return self._list[k]
        from gizmo_gym.tasks import generate_task

        return generate_task(self._gen, k)


# --------------------------------------------------------------------------------------------------
# episodes


def _initial_pose(task, k: int, name: str, seed: int):
    """``x0`` of task ``k`` under initializer ``name`` (the draw of ``tasks.stats.initializer_statistics``)."""
    from gizmo_gym.tasks import INITIALIZERS
    from gizmo_gym.tasks import initial_pose_for_task

    if name == "stored":
        return task.initial, task.initializer
    j = INITIALIZERS.index(name)
    return initial_pose_for_task(task, name, np.random.default_rng([seed, k, j])), name


def episode_seed(seed: int, k: int, j: int) -> int:
    """The policy's seed for task ``k`` from the ``j``-th requested initializer."""
    return int(np.random.SeedSequence([seed, k, j, 1]).generate_state(1)[0])


def _metrics(info: dict) -> dict:
    return {k: float(v) for k, v in info["metrics"].items()}


def is_hard(task, initial_metrics: dict, cfg: EvalConfig) -> bool:
    """The paper's hard subset: an asymmetric object whose initial pose is far off."""
    return task.symmetry is None and (initial_metrics["rotation_error_deg"] > cfg.hard_rot_deg
                                      or initial_metrics["add_sb_rel"] > cfg.hard_add_rel)


def run_episode(env, policy, task, x0, initializer: str, seed: int, *, record_observations: bool = False,
                keep=None) -> dict | None:
    """Run one episode to its end and return its record (plain Python, JSON-serialisable).

    Args:
        env: a ``GizmoPlacementEnv`` (its own ``initializer`` must be None: ``x0`` is given here).
        policy: a :class:`trainers.policies.Policy`.
        task: the task; ``x0`` its initial pose under ``initializer``.
        seed: reset seed of the env and the policy.
        record_observations: keep every observation (for the report's re-rendered samples).
        keep: optional ``keep(initial_metrics) -> bool``; when False the episode is skipped (returns None).

    Returns:
        A dict with the task's identity, ``initial_pose`` / ``final_pose``, ``initial_metrics`` /
        ``final_metrics``, ``turn_metrics`` (after each turn), ``actions`` (texts) and ``action_info``,
        ``turns``, ``stopped``, ``invalid_actions``, ``reward``; plus ``observations`` when recorded.
    """
    from gizmo_gym.conversation import build_conversation
    from trainers.policies import PolicyInput

    needs_images = getattr(policy, "needs_images", True)
    obs, info = env.reset(seed=seed, options={"task": task.with_initial(x0, initializer)})
    initial = _metrics(info)
    if keep is not None and not keep(initial):
        return None
    policy.reset(seed)
    observations, actions, action_info, turn_metrics = [obs], [], [], []
    reward, terminated, truncated = 0.0, False, False
    t0 = time.perf_counter()
    while not (terminated or truncated):
        if needs_images:
            conv = build_conversation(observations, actions)
            pin = PolicyInput(conv["messages"], conv["images"], info, env)
        else:
            pin = PolicyInput([], [], info, env)
        text = policy.act(pin)
        obs, reward, terminated, truncated, info = env.step(text)
        actions.append(text)
        a = info["action"]
        action_info.append({"name": a["name"], "valid": a["valid"], "reason": a["reason"]})
        turn_metrics.append(_metrics(info))
        if needs_images or record_observations:
            observations.append(obs)
    rec = {
        "task_id": task.task_id, "dataset": task.dataset, "category": task.category, "mismatch": task.mismatch,
        "symmetric": task.symmetry is not None, "initializer": initializer, "seed": int(seed),
        "initial_pose": x0.to_dict(), "final_pose": info["pose"],
        "initial_metrics": initial, "final_metrics": _metrics(info), "turn_metrics": turn_metrics,
        "actions": actions, "action_info": action_info, "turns": len(actions),
        "stopped": bool(action_info[-1]["valid"] and action_info[-1]["name"] == "stop"),
        "invalid_actions": int(sum(not a["valid"] for a in action_info)), "truncated": bool(truncated),
        "reward": float(reward), "wall_s": time.perf_counter() - t0,
    }
    if record_observations:
        rec["observations"] = observations
    return rec


def _make_env(cfg: EvalConfig, image_size: int | None = None):
    from gizmo_gym.env import GizmoPlacementEnv

    return GizmoPlacementEnv(max_turns=cfg.max_turns, num_views=cfg.num_views, invalid_action=cfg.invalid_action,
                             image_size=image_size or cfg.image_size)


_WORKER: dict = {}


def _worker_setup(cfg_dict: dict) -> None:
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    cfg = EvalConfig(**cfg_dict)
    from trainers.baselines import make_policy

    _WORKER.update(cfg=cfg, source=TaskSource(cfg.tasks, cfg.real, cfg.num, cfg.seed), env=_make_env(cfg),
                   policy=make_policy(cfg.policy, cfg.seed))


def _run_block(ks: list[int]) -> list[dict]:
    cfg, source, env, policy = (_WORKER[k] for k in ("cfg", "source", "env", "policy"))
    out = []
    for k in ks:
        task = source[k]
        for j, name in enumerate(cfg.initializers):
            x0, init_name = _initial_pose(task, k, name, cfg.seed)
            keep = (lambda m: is_hard(task, m, cfg)) if cfg.hard else None
            rec = run_episode(env, policy, task, x0, init_name, episode_seed(cfg.seed, k, j), keep=keep)
            if rec is not None:
                rec["index"] = k
                out.append(rec)
    return out


def evaluate(cfg: EvalConfig, progress: bool = True) -> dict:
    """Run every episode of ``cfg`` (in ``cfg.workers`` processes) and return ``{"meta", "episodes"}``."""
    cfg.validate()
    source = TaskSource(cfg.tasks, cfg.real, cfg.num, cfg.seed)
    shard_i, shard_n = _parse_shard(cfg.shard)
    blocks = [list(range(b, min(b + BLOCK, len(source)))) for b in range(0, len(source), BLOCK)]
    blocks = [b for i, b in enumerate(blocks) if i % shard_n == shard_i]
    t0 = time.perf_counter()
    results: list[list[dict]] = []
    cfg_dict = asdict(cfg)
    from tqdm import tqdm

    bar = tqdm(total=sum(map(len, blocks)), unit="task", disable=not progress, file=sys.stderr)
    # the importable module's functions, not __main__'s: spawned workers must be able to unpickle them
    import trainers.evaluate as mod

    if cfg.workers == 1:
        mod._worker_setup(cfg_dict)
        for b in blocks:
            results.append(mod._run_block(b))
            bar.update(len(b))
        mod._WORKER["env"].close()
        mod._WORKER.clear()
    else:
        os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # inherited by the spawned workers
        with mp.get_context("spawn").Pool(cfg.workers, initializer=mod._worker_setup, initargs=(cfg_dict,)) as pool:
            for res, b in zip(pool.imap(mod._run_block, blocks), blocks):  # imap keeps block order
                results.append(res)
                bar.update(len(b))
    bar.close()
    wall = time.perf_counter() - t0
    episodes = [e for r in results for e in r]
    meta = {"policy": cfg.policy, "tasks": source.name, "num_tasks": sum(map(len, blocks)), "config": cfg_dict,
            "num_episodes": len(episodes), "wall_s": wall, "workers": cfg.workers, "hard": cfg.hard}
    return {"meta": meta, "episodes": episodes}


# --------------------------------------------------------------------------------------------------
# tables


def summarize(metrics: list[dict], symmetric: list[bool], episodes: list[dict] | None = None) -> dict:
    """One table row from per-episode metric dicts (and, for the "after" row, the episode records).

    ADD-SB@k is the fraction with ``add_sb_rel < k``; rotation error and Rot@5° use the asymmetric objects
    only (None when there are none); turns, stop rate, invalid rate (invalid actions / actions) and reward
    are None for the "before" row.
    """
    n = len(metrics)
    if n == 0:
        return {"n": 0}
    add = np.array([m["add_sb_m"] for m in metrics])
    rel = np.array([m["add_sb_rel"] for m in metrics])
    rot = np.array([m["rotation_error_deg"] for m, s in zip(metrics, symmetric) if not s])
    row = {
        "n": n, "add_sb_m": float(add.mean()), "add_sb_median_m": float(np.median(add)),
        "add_sb_true_m": float(np.mean([m["add_sb_true_m"] for m in metrics])),
        **{f"add_sb_at_{k}": float((rel < k).mean()) for k in (0.1, 0.05, 0.01)},
        "iou_3d": float(np.mean([m["iou_3d"] for m in metrics])),
        "giou_3d": float(np.mean([m["giou_3d"] for m in metrics])),
        "n_asym": int(len(rot)),
        "rot_err_deg": float(rot.mean()) if len(rot) else None,
        "rot_err_median_deg": float(np.median(rot)) if len(rot) else None,
        "rot_at_5": float((rot <= 5.0).mean()) if len(rot) else None,
        "mean_turns": None, "stop_rate": None, "invalid_rate": None, "mean_reward": None,
    }
    if episodes is not None:
        n_actions = sum(e["turns"] for e in episodes)
        row.update(
            mean_turns=float(np.mean([e["turns"] for e in episodes])),
            stop_rate=float(np.mean([e["stopped"] for e in episodes])),
            invalid_rate=float(sum(e["invalid_actions"] for e in episodes) / max(n_actions, 1)),
            mean_reward=float(np.mean([e["reward"] for e in episodes])),
        )
    return row


def _rows_for(eps: list[dict]) -> dict:
    sym = [e["symmetric"] for e in eps]
    return {"before": summarize([e["initial_metrics"] for e in eps], sym),
            "after": summarize([e["final_metrics"] for e in eps], sym, eps)}


def table_rows(episodes: list[dict]) -> dict:
    """``{initializer: {"before", "after", "datasets": {name: {"before", "after"}}}}`` from episode records."""
    out: dict = {}
    for name in dict.fromkeys(e["initializer"] for e in episodes):
        eps = [e for e in episodes if e["initializer"] == name]
        entry = _rows_for(eps)
        entry["datasets"] = {d: _rows_for([e for e in eps if e["dataset"] == d]) for d in sorted({e["dataset"] for e in eps})}
        out[name] = entry
    return out


def _cell(key: str, v) -> str:
    if v is None:
        return "–"
    if key == "n":
        return str(v)
    if key in _PERCENT:
        return f"{100 * v:.1f}%"
    if key == "add_sb_m":
        return f"{v:.4f}"
    if key in ("rot_err_deg", "mean_turns"):
        return f"{v:.2f}"
    return f"{v:.3f}"


def format_markdown(rows: dict, policy: str, columns=COLUMNS, per_dataset: bool = True) -> str:
    """The results table: per initializer a "before refinement" row and the policy's row, overall and
    (when the set has several data sets) per data set."""
    head = "| initializer | dataset | row | " + " | ".join(h for _, h in columns) + " |"
    lines = [head, "|" + "---|" * (3 + len(columns))]
    for init, entry in rows.items():
        groups = [("all", entry)]
        if per_dataset and len(entry["datasets"]) > 1:
            groups += list(entry["datasets"].items())
        for ds, g in groups:
            for which, label in (("before", "before refinement"), ("after", policy)):
                cells = " | ".join(_cell(k, g[which].get(k)) for k, _ in columns)
                lines.append(f"| {init} | {ds} | {label} | {cells} |")
    return "\n".join(lines)


def write_outputs(result: dict, out: str | Path, report: bool = True) -> dict:
    """Write ``results.json``, ``results.md``, ``results.csv``, ``episodes.json`` (and ``report.html``)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    meta, episodes = result["meta"], result["episodes"]
    rows = table_rows(episodes)
    (out / "results.json").write_text(json.dumps({"meta": meta, "initializers": rows}, indent=1))
    (out / "episodes.json").write_text(json.dumps(episodes))
    columns = HARD_COLUMNS if meta.get("hard") else COLUMNS
    md = [f"Policy `{meta['policy']}` on {meta['tasks']} ({meta['num_tasks']} tasks, {meta['num_episodes']} episodes"
          f"{', hard subset' if meta.get('hard') else ''}); {meta['wall_s']:.1f} s with {meta['workers']} worker(s).", "",
          format_markdown(rows, meta["policy"], columns)]
    (out / "results.md").write_text("\n".join(md) + "\n")
    keys = [k for k, _ in COLUMNS] + ["add_sb_median_m", "add_sb_true_m", "rot_err_median_deg", "n_asym"]
    with open(out / "results.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["initializer", "dataset", "row"] + keys)
        for init, entry in rows.items():
            for ds, g in [("all", entry)] + list(entry["datasets"].items()):
                for which in ("before", "after"):
                    w.writerow([init, ds, "before refinement" if which == "before" else meta["policy"]]
                               + ["" if g[which].get(k) is None else g[which][k] for k in keys])
    if report:
        from trainers.report import write_report

        write_report(out, meta, rows, episodes)
    return rows


def merge_results(dirs: list[str | Path]) -> dict:
    """Concatenate shard outputs (``episodes.json`` + ``results.json`` meta) into one result, in task order."""
    metas, episodes = [], []
    for d in dirs:
        d = Path(d)
        if not (d / "episodes.json").is_file():
            raise GizmoError(f"merge: no episodes.json in {d}")
        metas.append(json.loads((d / "results.json").read_text())["meta"])
        episodes += json.loads((d / "episodes.json").read_text())
    if len({(m["policy"], m["tasks"]) for m in metas}) != 1:
        raise GizmoError("merge: the shards come from different policies or task sets")
    order = {n: i for i, n in enumerate(metas[0]["config"]["initializers"])}
    episodes.sort(key=lambda e: (e["index"], order.get(e["initializer"], 0)))
    meta = dict(metas[0], num_tasks=sum(m["num_tasks"] for m in metas), num_episodes=len(episodes),
                wall_s=sum(m["wall_s"] for m in metas), shards=[str(d) for d in dirs])
    return {"meta": meta, "episodes": episodes}


def combine_markdown(dirs: list[str | Path], columns=None) -> str:
    """One table over several runs on the same tasks: per initializer the "before refinement" row once,
    then one row per policy (overall rows only)."""
    runs = [json.loads((Path(d) / "results.json").read_text()) for d in dirs]
    hard = any(r["meta"].get("hard") for r in runs)
    columns = columns or (HARD_COLUMNS if hard else COLUMNS)
    lines = ["| initializer | policy | " + " | ".join(h for _, h in columns) + " |", "|" + "---|" * (2 + len(columns))]
    inits = list(dict.fromkeys(i for r in runs for i in r["initializers"]))
    for init in inits:
        have = [r for r in runs if init in r["initializers"]]
        before = have[0]["initializers"][init]["before"]
        lines.append(f"| {init} | before refinement | " + " | ".join(_cell(k, before.get(k)) for k, _ in columns) + " |")
        for r in have:
            after = r["initializers"][init]["after"]
            lines.append(f"| {init} | {r['meta']['policy']} | " + " | ".join(_cell(k, after.get(k)) for k, _ in columns) + " |")
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------------
# CLI


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m trainers.evaluate", description="Score a GizmoAct policy with the paper's pose metrics")
    p.add_argument("--config", default=None, help="YAML of an EvalConfig (configs/eval/*.yaml); flags override it")
    p.add_argument("--policy", default=None, help="noop | random | expert | icp | icp-single | hf:PATH")
    p.add_argument("--num", type=int, default=None, help="number of tasks (default: all of a directory, 20 generated)")
    p.add_argument("--tasks", default=None, help="task directory or task-generation YAML (default: the env's generator)")
    p.add_argument("--real", default=None, help="'ycbv' (../shared/realdata/ycbv) or a directory of real tasks")
    p.add_argument("--initializer", default=None, help="comma-separated initializers (default: all four) or 'stored'")
    p.add_argument("--hard", action="store_true", default=None, help="only the hard subset (paper Table 6); default initializer any6d")
    p.add_argument("--workers", type=int, default=None, help="worker processes (results identical for any count)")
    p.add_argument("--shard", default=None, help="I/N: only shard I of N (blocks of 8 tasks)")
    p.add_argument("--image-size", type=int, default=None, help="observation image size (small is fine for noop/random/expert/icp)")
    p.add_argument("--num-views", type=int, default=None, help="main views, 1..4")
    p.add_argument("--max-turns", type=int, default=None, help="turn budget (12)")
    p.add_argument("--seed", type=int, default=None, help="seed of initial poses and policies")
    p.add_argument("--report-samples", type=int, default=None, help="episodes shown turn by turn in report.html")
    p.add_argument("--no-report", action="store_true", help="skip report.html")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--merge", nargs="+", default=None, help="merge these shard output directories into --out")
    p.add_argument("--combine", nargs="+", default=None, help="write one Markdown table of these runs to --out (a .md file)")
    p.add_argument("--out", required=True, help="output directory (or .md file with --combine)")
    return p


def config_from_args(a) -> EvalConfig:
    """An :class:`EvalConfig` from the YAML (if any) with the given flags on top."""
    cfg = EvalConfig.from_yaml(a.config) if a.config else EvalConfig()
    for flag, name in (("policy", "policy"), ("num", "num"), ("tasks", "tasks"), ("real", "real"), ("hard", "hard"),
                       ("workers", "workers"), ("shard", "shard"), ("image_size", "image_size"), ("num_views", "num_views"),
                       ("max_turns", "max_turns"), ("seed", "seed"), ("report_samples", "report_samples")):
        v = getattr(a, flag)
        if v is not None:
            setattr(cfg, name, v)
    if a.initializer is not None:
        cfg.initializers = [s.strip() for s in a.initializer.split(",") if s.strip()]
    elif a.hard and not (a.config and "initializers" in (_yaml_keys(a.config))):
        cfg.initializers = ["any6d"]
    cfg.out = a.out
    return cfg


def _yaml_keys(path) -> set:
    import yaml

    return set(yaml.safe_load(Path(path).read_text()) or {})


def main(argv=None) -> int:
    a = _parser().parse_args(argv)
    try:
        if a.combine:
            text = combine_markdown(a.combine)
            Path(a.out).parent.mkdir(parents=True, exist_ok=True)
            Path(a.out).write_text(text + "\n")
            print(text)
            return 0
        if a.merge:
            result = merge_results(a.merge)
            write_outputs(result, a.out, report=not a.no_report)
            print((Path(a.out) / "results.md").read_text())
            return 0
        cfg = config_from_args(a)
        result = evaluate(cfg, progress=not a.no_progress)
        write_outputs(result, cfg.out, report=not a.no_report)
        print((Path(cfg.out) / "results.md").read_text())
        return 0
    except GizmoError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())

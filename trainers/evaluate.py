"""``python -m trainers.evaluate``: score a policy on GizmoAct tasks with the paper's pose metrics (Sec. 3.2).

    python -m trainers.evaluate --policy NAME [--num N] [--tasks DIR|CONFIG | --real ycbv|DIR]
                                [--initializer I[,I...]] [--hard] [--workers K] [--shard I/N]
                                [--image-size S] [--num-views V] [--config configs/eval/X.yaml] --out DIR
    python -m trainers.evaluate --merge DIR [DIR ...] --out DIR        # shards -> one result
    python -m trainers.evaluate --combine DIR [DIR ...] --out FILE.md  # several policies -> one table

Policies: ``noop``, ``random``, ``expert``, ``icp``, ``icp-single`` (:mod:`trainers.baselines`) and
``hf:PATH`` (a transformers VLM checkpoint). Every task runs to the end (``stop``, an invalid action, or
the turn limit) from every requested initializer (:mod:`trainers.episodes`: task source, initial poses,
seeds, the episode loop); every metric comes from the env's ``evaluate`` (``info["metrics"]``).

Outputs in ``DIR``: ``results.json`` (one entry per initializer: the "before" and "after" rows overall and per
dataset, with the table's columns; :mod:`trainers.tables`), ``results.md``, ``results.csv``, ``episodes.json``
(every episode: initial and final pose, per-turn metrics and actions) and ``report.html`` (:mod:`trainers.report`).

This module holds the run's config (:class:`EvalConfig`), the worker pool, shard merging and the CLI.
Workers: episodes are grouped in blocks of :data:`BLOCK` consecutive tasks (a generated scene is shared by
consecutive seeds); blocks go to a process pool (:mod:`gizmo_gym.workers`: a worker whose setup raises,
e.g. on an unknown policy, or that dies stops the run with that error instead of hanging); results are put
back in task order, and each episode depends only on its (task, initializer, seed), so the output is
identical whatever the worker count.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

from gizmo_gym.env_config import IMAGE_SIZE_RANGE, EnvConfig, make_env
from gizmo_gym.config import check_int
from gizmo_gym.errors import ConfigError, GizmoError
from gizmo_gym.sharding import parse_shard, shard_arg
from trainers.episodes import TaskSource, episode_seed, initial_pose, is_hard, run_episode
from trainers.tables import (
    COLUMNS, HARD_COLUMNS, combined_markdown, csv_table, format_markdown, summarize, table_rows,
)

__all__ = [
    "EvalConfig", "TaskSource", "run_episode", "evaluate", "summarize", "table_rows", "format_markdown",
    "write_outputs", "merge_results", "combine_markdown", "COLUMNS", "HARD_COLUMNS", "BLOCK", "main",
]

#: Consecutive tasks handed to one worker at a time (one shard unit).
BLOCK = 8
#: Env options that older runs (before ``env:`` was nested) kept at the top level of ``meta["config"]``.
_FLAT_ENV_KEYS = ("max_turns", "num_views", "image_size", "invalid_action")


@dataclass
class EvalConfig:
    """Everything one evaluation run depends on (YAML: ``configs/eval/*.yaml``; CLI flags override it).

    Attributes:
        policy: ``noop``, ``random``, ``expert``, ``icp``, ``icp-single`` or ``hf:PATH``.
        tasks: a directory of task files, a task-generation YAML (``configs/tasks/*.yaml``), or None for the
            env's embedded default generator (``gizmo_gym.tasks.default_config()``).
        real: ``"ycbv"`` (the real YCB-Video frames in ``../shared/realdata/ycbv``) or a directory of real
            task files; replaces ``tasks``.
        num: number of tasks (``num`` from ``first_task`` on; None = the rest of a directory, 20 generated).
        first_task: index of the first task (generated: its task seed), so that ``first_task: 900000`` gives
            a split disjoint from the test tasks ``0 .. num - 1`` (scenes too: a scene holds
            ``targets_per_scene`` consecutive seeds).
        initializers: initial-pose distributions to evaluate from (``gizmo_gym.tasks.INITIALIZERS``), or
            ``["stored"]`` for each task's stored ``x0``.
        seed: seeds the initial poses (``[seed, k, j]``) and the policies (per episode).
        hard: keep only the paper's hard subset (Table 6): asymmetric objects whose initial pose has a
            rotation error above ``hard_rot_deg`` or an ADD-SB above ``hard_add_rel`` of the diameter.
        hard_rot_deg: rotation-error bound of the hard subset (degrees).
        hard_add_rel: ADD-SB / diameter bound of the hard subset.
        env: the env's options (``gizmo_gym.env_config.EnvConfig``): ``max_turns`` (the paper's 12),
            ``num_views``, ``image_size``, ``invalid_action``, ... Policies that do not look at images
            (noop, random, expert, icp) may use a small ``image_size`` for speed; the report re-renders its
            sample episodes at ``report_image_size``. ``env.tasks``, ``env.task_config`` and
            ``env.initializer`` stay null: ``tasks`` / ``real`` and ``initializers`` pick them per episode.
        workers: processes (1 = in this process).
        shard: ``"I/N"``: evaluate only blocks ``b`` with ``b % N == I``; merge shards with ``--merge``.
        blank_images: every image the policy sees is a constant grey image (the same episodes otherwise): the
            control for "does the policy use its images" (meaningful for ``hf:`` policies).
        report_samples: episodes shown turn by turn in the HTML report.
        report_image_size: image size of the report's re-rendered sample episodes.
        out: output directory.
    """

    policy: str = "noop"
    tasks: str | None = None
    real: str | None = None
    num: int | None = None
    first_task: int = 0
    initializers: list[str] = field(default_factory=lambda: ["random", "boxer", "any6d", "sam3d"])
    seed: int = 0
    hard: bool = False
    hard_rot_deg: float = 30.0
    hard_add_rel: float = 0.1
    env: EnvConfig = field(default_factory=EnvConfig)
    workers: int = 1
    shard: str | None = None
    blank_images: bool = False
    report_samples: int = 6
    report_image_size: int = 448
    out: str = "out/eval"

    def validate(self) -> "EvalConfig":
        """Check every field (the env's through ``EnvConfig.validate``); return ``self``.

        Raises:
            ConfigError: naming the first bad field and what is allowed.
        """
        from gizmo_gym.tasks import INITIALIZERS

        if not isinstance(self.env, EnvConfig):
            raise ConfigError(f"env: expected an EnvConfig, got {type(self.env).__name__}")
        self.env.validate()
        for name, instead in (("tasks", "tasks or real"), ("task_config", "tasks"), ("initializer", "initializers")):
            if getattr(self.env, name) is not None:
                raise ConfigError(f"env.{name}: must be null for evaluation (set {instead} instead), "
                                  f"got {getattr(self.env, name)!r}")
        bad = [i for i in self.initializers if i not in (*INITIALIZERS, "stored")]
        if not self.initializers or bad:
            raise ConfigError(f"initializers: expected names from {list(INITIALIZERS)} or 'stored', got {self.initializers}")
        if self.num is not None and self.num < 1:
            raise ConfigError(f"num: expected an integer >= 1 or null, got {self.num!r}")
        check_int("first_task", self.first_task, 0, 2**31 - 2)
        if self.workers < 1:
            raise ConfigError(f"workers: expected an integer >= 1, got {self.workers!r}")
        if self.report_samples < 0:
            raise ConfigError(f"report_samples: expected an integer >= 0, got {self.report_samples!r}")
        lo, hi = IMAGE_SIZE_RANGE
        if not lo <= self.report_image_size <= hi:
            raise ConfigError(f"report_image_size: expected an integer from {lo} to {hi}, got {self.report_image_size!r}")
        parse_shard(self.shard)
        return self

    @classmethod
    def from_yaml(cls, path: str | Path) -> "EvalConfig":
        """Load a config through ``gizmo_gym.config`` (unknown keys and mistyped values are rejected)."""
        from gizmo_gym.config import load_config

        return load_config(path, cls)

    @classmethod
    def from_dict(cls, data: dict) -> "EvalConfig":
        """The config of a written run (``results.json``'s ``meta["config"]``); the flat env keys of runs
        written before ``env:`` was nested move under ``env``."""
        from gizmo_gym.config import from_dict

        data = dict(data)
        env = dict(data.pop("env", None) or {})
        env.update({k: data.pop(k) for k in _FLAT_ENV_KEYS if k in data})
        return from_dict(cls, {**data, "env": env})


# --------------------------------------------------------------------------------------------------
# worker pool: one env and one policy per process, blocks of tasks in, episode records out

_WORKER: dict = {}


def _worker_setup(cfg: EvalConfig, policy=None) -> None:
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    from trainers.baselines import make_policy

    _WORKER.update(cfg=cfg, source=TaskSource(cfg.tasks, cfg.real, cfg.num, cfg.seed, cfg.first_task), env=make_env(cfg.env),
                   policy=policy if policy is not None else make_policy(cfg.policy, cfg.seed))


def _run_block(ks: list[int]) -> list[dict]:
    cfg, source, env, policy = (_WORKER[k] for k in ("cfg", "source", "env", "policy"))
    out = []
    for k in ks:
        task = source[k]
        for j, name in enumerate(cfg.initializers):
            x0, init_name = initial_pose(task, k, name, cfg.seed)
            keep = (lambda m: is_hard(task, m, cfg.hard_rot_deg, cfg.hard_add_rel)) if cfg.hard else None
            rec = run_episode(env, policy, task, x0, init_name, episode_seed(cfg.seed, k, j), keep=keep,
                              blank_images=cfg.blank_images)
            if rec is not None:
                rec["index"] = k
                out.append(rec)
    return out


def evaluate(cfg: EvalConfig, progress: bool = True, policy=None) -> dict:
    """Run every episode of ``cfg`` (in ``cfg.workers`` processes) and return ``{"meta", "episodes"}``.

    ``policy``: an already built :class:`trainers.policies.Policy` to score instead of building ``cfg.policy``
    (which then only names it in the results), e.g. a model being trained; needs ``cfg.workers == 1``.
    """
    cfg.validate()
    if policy is not None and cfg.workers != 1:
        raise ConfigError(f"workers: an in-memory policy runs in this process only (workers 1), got {cfg.workers}")
    source = TaskSource(cfg.tasks, cfg.real, cfg.num, cfg.seed, cfg.first_task)
    shard = parse_shard(cfg.shard)
    blocks = [list(range(b, min(b + BLOCK, len(source)))) for b in range(0, len(source), BLOCK)]
    blocks = [b for i, b in enumerate(blocks) if shard.owns(i)]
    t0 = time.perf_counter()
    results: list[list[dict]] = []
    from tqdm import tqdm

    bar = tqdm(total=sum(map(len, blocks)), unit="task", disable=not progress, file=sys.stderr)
    # the importable module's functions, not __main__'s: spawned workers must be able to unpickle them
    import trainers.evaluate as mod

    if cfg.workers == 1:
        mod._worker_setup(cfg, policy)
        for b in blocks:
            results.append(mod._run_block(b))
            bar.update(len(b))
        mod._WORKER["env"].close()
        mod._WORKER.clear()
    else:
        # a worker whose setup fails (e.g. an unknown policy) or that dies stops the run with that error
        from gizmo_gym.workers import run_in_processes

        os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # inherited by the spawned workers
        for res, b in zip(run_in_processes(mod._run_block, blocks, cfg.workers, setup=mod._worker_setup, setup_args=(cfg,)),
                          blocks):  # in block order
            results.append(res)
            bar.update(len(b))
    bar.close()
    wall = time.perf_counter() - t0
    episodes = [e for r in results for e in r]
    meta = {"policy": cfg.policy + (" (images blanked)" if cfg.blank_images else ""), "tasks": source.name, "num_tasks": sum(map(len, blocks)), "config": asdict(cfg),
            "num_episodes": len(episodes), "wall_s": wall, "workers": cfg.workers, "hard": cfg.hard}
    return {"meta": meta, "episodes": episodes}


# --------------------------------------------------------------------------------------------------
# outputs, shards, several runs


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
    with open(out / "results.csv", "w", newline="") as f:
        csv.writer(f).writerows(csv_table(rows, meta["policy"]))
    if report:
        from trainers.report import write_report

        write_report(out, meta, rows, episodes)
    return rows


def _read_json(path: Path, what: str):
    """A JSON output of an earlier run; a missing or unreadable file is a ``ConfigError`` naming it."""
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise ConfigError(f"{what}: {path}: missing or not valid JSON ({type(e).__name__}) -- is it the --out of a "
                          f"trainers.evaluate run?") from None


def merge_results(dirs: list[str | Path]) -> dict:
    """Concatenate shard outputs (``episodes.json`` + ``results.json`` meta) into one result, in task order.

    Raises:
        ConfigError: a directory without ``episodes.json``, or shards of different policies or task sets.
    """
    metas, episodes = [], []
    for d in dirs:
        d = Path(d)
        if not (d / "episodes.json").is_file():
            raise ConfigError(f"merge: no episodes.json in {d}")
        meta = _read_json(d / "results.json", "merge")["meta"]
        metas.append(dict(meta, config=asdict(EvalConfig.from_dict(meta["config"]))))
        episodes += _read_json(d / "episodes.json", "merge")
    if len({(m["policy"], m["tasks"]) for m in metas}) != 1:
        raise ConfigError("merge: the shards come from different policies or task sets")
    order = {n: i for i, n in enumerate(metas[0]["config"]["initializers"])}
    episodes.sort(key=lambda e: (e["index"], order.get(e["initializer"], 0)))
    meta = dict(metas[0], num_tasks=sum(m["num_tasks"] for m in metas), num_episodes=len(episodes),
                wall_s=sum(m["wall_s"] for m in metas), shards=[str(d) for d in dirs])
    return {"meta": meta, "episodes": episodes}


def combine_markdown(dirs: list[str | Path], columns=None) -> str:
    """One table over several runs on the same tasks: per initializer the "before refinement" row once,
    then one row per policy (overall rows only)."""
    return combined_markdown([_read_json(Path(d) / "results.json", "combine") for d in dirs], columns)


# --------------------------------------------------------------------------------------------------
# CLI


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m trainers.evaluate", description="Score a GizmoAct policy with the paper's pose metrics")
    p.add_argument("--config", default=None, help="YAML of an EvalConfig (configs/eval/*.yaml); flags override it")
    p.add_argument("--policy", default=None, help="noop | random | expert | icp | icp-single | hf:PATH")
    p.add_argument("--num", type=int, default=None, help="number of tasks (default: all of a directory, 20 generated)")
    p.add_argument("--first-task", type=int, default=None, help="index (generated: seed) of the first task (default 0)")
    p.add_argument("--tasks", default=None, help="task directory or task-generation YAML (default: the env's generator)")
    p.add_argument("--real", default=None, help="'ycbv' (../shared/realdata/ycbv) or a directory of real tasks")
    p.add_argument("--initializer", default=None, help="comma-separated initializers (default: all four) or 'stored'")
    p.add_argument("--hard", action="store_true", default=None, help="only the hard subset (paper Table 6); default initializer any6d")
    p.add_argument("--workers", type=int, default=None, help="worker processes (results identical for any count)")
    p.add_argument("--shard", type=shard_arg, default=None, help="I/N: only shard I of N (blocks of 8 tasks)")
    p.add_argument("--image-size", type=int, default=None, help="observation image size (small is fine for noop/random/expert/icp)")
    p.add_argument("--num-views", type=int, default=None, help="main views, 1..4")
    p.add_argument("--max-turns", type=int, default=None, help="turn budget (12)")
    p.add_argument("--seed", type=int, default=None, help="seed of initial poses and policies")
    p.add_argument("--report-samples", type=int, default=None, help="episodes shown turn by turn in report.html")
    p.add_argument("--blank-images", action="store_true", default=None,
                   help="replace every image the policy sees by a constant grey image (the blind control)")
    p.add_argument("--no-report", action="store_true", help="skip report.html")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--merge", nargs="+", default=None, help="merge these shard output directories into --out")
    p.add_argument("--combine", nargs="+", default=None, help="write one Markdown table of these runs to --out (a .md file)")
    p.add_argument("--out", required=True, help="output directory (or .md file with --combine)")
    return p


#: (flag attribute, EvalConfig field) of the run flags; (flag attribute, EnvConfig field) of the env flags.
_RUN_FLAGS = (("policy", "policy"), ("num", "num"), ("first_task", "first_task"), ("tasks", "tasks"), ("real", "real"), ("hard", "hard"),
              ("workers", "workers"), ("seed", "seed"), ("report_samples", "report_samples"),
              ("blank_images", "blank_images"))
_ENV_FLAGS = (("image_size", "image_size"), ("num_views", "num_views"), ("max_turns", "max_turns"))


def config_from_args(a) -> EvalConfig:
    """An :class:`EvalConfig` from the YAML (if any) with the given flags on top (``--image-size``,
    ``--num-views``, ``--max-turns`` set ``env.*``)."""
    cfg = EvalConfig.from_yaml(a.config) if a.config else EvalConfig()
    for flag, name in _RUN_FLAGS:
        v = getattr(a, flag)
        if v is not None:
            setattr(cfg, name, v)
    env = {name: getattr(a, flag) for flag, name in _ENV_FLAGS if getattr(a, flag) is not None}
    cfg.env = cfg.env.replace(**env)
    if a.shard is not None:
        cfg.shard = f"{a.shard.index}/{a.shard.count}"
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
    except (GizmoError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())

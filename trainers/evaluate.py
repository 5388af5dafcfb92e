"""``python -m trainers.evaluate``: score a policy on GizmoAct tasks with the paper's pose metrics (Sec. 3.2).

    python -m trainers.evaluate --policy NAME [--num N] [--tasks DIR|CONFIG | --real ycbv|DIR]
                                [--initializer I[,I...]] [--hard] [--workers K | --ray ADDRESS] [--shard I/N]
                                [--image-size S] [--num-views V] [--config configs/eval/X.yaml]
                                [--overwrite] --out DIR
    python -m trainers.evaluate --policy openai:MODEL [--base-url URL] [--api-key KEY] [--concurrency K]
                                [--max-retries R] [--request-timeout S] ... --out DIR   # a served VLM
    python -m trainers.evaluate --merge DIR [DIR ...] --out DIR        # shards -> one result
    python -m trainers.evaluate --combine DIR [DIR ...] --out FILE.md  # several policies -> one table

Policies: ``noop``, ``random``, ``expert``, ``icp``, ``icp-single`` (:mod:`trainers.baselines`),
``hf:PATH`` (a transformers VLM checkpoint) and ``openai:MODEL`` (a model behind an OpenAI-compatible server,
:mod:`trainers.served`: ``served.concurrency`` episodes at once in this process). Every task runs to the end (``stop``, an invalid action, or
the turn limit) from every requested initializer (:mod:`trainers.episodes`: task source, initial poses,
seeds, the episode loop); every metric comes from the env's ``evaluate`` (``info["metrics"]``).

Outputs in ``DIR``: ``results.json`` (one entry per initializer: the "before" and "after" rows overall and per
dataset, with the table's columns; :mod:`trainers.tables`), ``results.md``, ``results.csv``, ``episodes.json``
(every episode: initial and final pose, per-turn metrics and actions) and ``report.html`` (:mod:`trainers.report`).

Resume: the CLI appends every finished episode to ``DIR/episodes.partial.jsonl`` (:class:`Journal`; flushed and
fsynced per episode, per block with ``--workers K > 1``). A run started again with the same config (the fields
of :func:`run_identity`) skips the episodes it holds, so the final outputs equal an uninterrupted run's; a
journal of another config is refused, naming the fields that differ, unless ``--overwrite``. Transport
failures of a served policy are run again on resume. The journal is removed once the outputs are written.

This module holds the run's config (:class:`EvalConfig`), the journal, the worker pool, shard merging and the CLI.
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
from trainers.served import ServedConfig, is_served, served_summary
from trainers.tables import (
    COLUMNS, HARD_COLUMNS, combined_markdown, csv_table, format_markdown, summarize, table_rows,
)

__all__ = [
    "EvalConfig", "TaskSource", "run_episode", "evaluate", "summarize", "table_rows", "format_markdown",
    "write_outputs", "merge_results", "combine_markdown", "COLUMNS", "HARD_COLUMNS", "BLOCK", "main",
    "Journal", "JOURNAL_NAME", "run_identity", "ServedConfig",
]

#: Consecutive tasks handed to one worker at a time (one shard unit).
BLOCK = 8
#: The journal of finished episodes in ``--out`` (see :class:`Journal`).
JOURNAL_NAME = "episodes.partial.jsonl"
#: Fields of :class:`EvalConfig` that do not change any episode's record (left out of :func:`run_identity`).
_RUNTIME_FIELDS = ("workers", "report_samples", "report_image_size", "out", "served.base_url", "served.concurrency",
                   "served.max_retries", "served.request_timeout", "served.backoff_s", "served.backoff_max_s")
#: Env options that older runs (before ``env:`` was nested) kept at the top level of ``meta["config"]``.
_FLAT_ENV_KEYS = ("max_turns", "num_views", "image_size", "invalid_action")


@dataclass
class EvalConfig:
    """Everything one evaluation run depends on (YAML: ``configs/eval/*.yaml``; CLI flags override it).

    Attributes:
        policy: ``noop``, ``random``, ``expert``, ``icp``, ``icp-single``, ``hf:PATH`` or ``openai:MODEL``.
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
        max_new_tokens: per-turn token cap of ``hf:`` policies (an action is well under 96 tokens).
        served: how an ``openai:MODEL`` policy reaches its server (:class:`trainers.served.ServedConfig`:
            ``base_url``, ``concurrency``, ``max_retries``, ``request_timeout``, ``max_tokens``, ...); the API
            key is never part of the config (``--api-key`` or ``OPENAI_API_KEY``).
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
    max_new_tokens: int = 96
    served: ServedConfig = field(default_factory=ServedConfig)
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
        if not isinstance(self.served, ServedConfig):
            raise ConfigError(f"served: expected a ServedConfig, got {type(self.served).__name__}")
        self.served.validate()
        if is_served(self.policy) and self.workers != 1:
            raise ConfigError(f"workers: an openai: policy runs its episodes concurrently in one process (set "
                              f"served.concurrency / --concurrency instead), got workers {self.workers}")
        check_int("max_new_tokens", self.max_new_tokens, 1, 4096)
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
# the journal: finished episodes on disk, so that a killed run resumes


def run_identity(cfg: EvalConfig) -> dict:
    """The config fields that decide the episodes, flattened (``"env.max_turns"``, ``"served.max_tokens"``):
    every field but the runtime ones (worker count, report settings, ``out``, the served transport)."""
    flat: dict = {}

    def walk(prefix: str, d: dict) -> None:
        for k, v in d.items():
            if isinstance(v, dict):
                walk(f"{prefix}{k}.", v)
            else:
                flat[prefix + k] = v

    walk("", asdict(cfg))
    return json.loads(json.dumps({k: v for k, v in flat.items() if k not in _RUNTIME_FIELDS}))


class Journal:
    """Finished episodes of one run: a header line ``{"journal": 1, "identity": ...}``, then one line
    ``{"k": task index, "j": initializer position, "episode": record or null}`` per episode (null: skipped by
    the hard-subset filter), each flushed and fsynced.

    Opening an existing journal loads its episodes into :attr:`done` (a transport failure's record is not
    loaded: the episode runs again) and cuts off a torn last line (a kill mid-write).

    Args:
        path: the file (created with its directory).
        identity: :func:`run_identity` of the run.
        overwrite: start over even when ``path`` holds another run's journal.

    Raises:
        ConfigError: ``path`` holds the journal of another config (naming the differing fields), or a
            line before the last one is not valid JSON.
    """

    def __init__(self, path: str | Path, identity: dict, overwrite: bool = False):
        self.path = Path(path)
        self.identity = json.loads(json.dumps(identity))
        self.done: dict[tuple[int, int], dict | None] = {}
        if self.path.is_file() and not overwrite and self._load():
            self._f = open(self.path, "a")
        else:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._f = open(self.path, "w")
            self._write({"journal": 1, "identity": self.identity})

    def _load(self) -> bool:
        """Read the journal; False when it holds no complete header (start it anew)."""
        raw = self.path.read_bytes()
        complete = raw[: raw.rfind(b"\n") + 1]
        lines = complete.decode().splitlines()
        if not lines:
            return False
        try:
            header = json.loads(lines[0])
            theirs = header["identity"]
        except (ValueError, KeyError, TypeError):
            raise ConfigError(f"{self.path}: not a trainers.evaluate journal (use --overwrite or another --out)") from None
        if theirs != self.identity:
            keys = sorted(set(theirs) | set(self.identity))
            diff = [f"{k}: {theirs.get(k, '<unset>')!r} (journal) vs {self.identity.get(k, '<unset>')!r} (this run)"
                    for k in keys if theirs.get(k, "<unset>") != self.identity.get(k, "<unset>")]
            raise ConfigError(f"{self.path} holds the episodes of another config ({'; '.join(diff)}); "
                              "run with --overwrite to start over, or use another --out")
        for n, line in enumerate(lines[1:], start=2):
            try:
                d = json.loads(line)
                key, rec = (int(d["k"]), int(d["j"])), d["episode"]
            except (ValueError, KeyError, TypeError):
                raise ConfigError(f"{self.path}: line {n} is not a journal entry (use --overwrite to start over)") from None
            if rec is not None and "transport_error" in rec:
                self.done.pop(key, None)  # no answer from the server: run it again
            else:
                self.done[key] = rec
        if len(complete) != len(raw):  # a torn last line: the episode runs again
            with open(self.path, "r+b") as f:
                f.truncate(len(complete))
        return True

    def _write(self, obj) -> None:
        self._f.write(json.dumps(obj) + "\n")
        self._f.flush()
        os.fsync(self._f.fileno())

    def append(self, k: int, j: int, record: dict | None) -> None:
        """Add one finished episode (flushed and fsynced before returning)."""
        self._write({"k": int(k), "j": int(j), "episode": record})

    def close(self) -> None:
        self._f.close()


# --------------------------------------------------------------------------------------------------
# worker pool: one env and one policy per process, episodes in, episode records out

_WORKER: dict = {}


def _worker_setup(cfg: EvalConfig, policy=None) -> None:
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    from trainers.baselines import make_policy

    _WORKER.update(cfg=cfg, source=TaskSource(cfg.tasks, cfg.real, cfg.num, cfg.seed, cfg.first_task), env=make_env(cfg.env),
                   policy=policy if policy is not None else make_policy(cfg.policy, cfg.seed, cfg.max_new_tokens))


def _prepare(cfg: EvalConfig, source: TaskSource, k: int, j: int, cache: dict | None = None):
    """``(task, x0, initializer, seed, keep)`` of episode ``(k, j)``; ``cache`` keeps the last task loaded."""
    if cache is not None and cache.get("k") == k:
        task = cache["task"]
    else:
        task = source[k]
        if cache is not None:
            cache.update(k=k, task=task)
    x0, init_name = initial_pose(task, k, cfg.initializers[j], cfg.seed)
    keep = (lambda m: is_hard(task, m, cfg.hard_rot_deg, cfg.hard_add_rel)) if cfg.hard else None
    return task, x0, init_name, episode_seed(cfg.seed, k, j), keep


def _run_units(units: list[tuple[int, int]]) -> list[tuple[int, int, dict | None]]:
    """Run episodes ``(task index, initializer position)`` in this worker: ``(k, j, record or None)``."""
    cfg, source, env, policy = (_WORKER[k] for k in ("cfg", "source", "env", "policy"))
    out = []
    for k, j in units:
        task, x0, init_name, seed, keep = _prepare(cfg, source, k, j, _WORKER.setdefault("task_cache", {}))
        out.append((k, j, run_episode(env, policy, task, x0, init_name, seed, keep=keep, blank_images=cfg.blank_images)))
    return out


def evaluate(cfg: EvalConfig, progress: bool = True, policy=None, *, journal: str | Path | None = None,
             overwrite: bool = False, api_key: str | None = None, ray: str | None = None) -> dict:
    """Run every episode of ``cfg`` (in ``cfg.workers`` processes) and return ``{"meta", "episodes"}``.

    ``policy``: an already built :class:`trainers.policies.Policy` to score instead of building ``cfg.policy``
    (which then only names it in the results), e.g. a model being trained; needs ``cfg.workers == 1``.
    ``journal``: a :class:`Journal` file: finished episodes are appended to it, and the episodes it already
    holds for this config are not run again (the CLI uses ``DIR/episodes.partial.jsonl``); ``overwrite``
    starts it over when it holds another config's. ``api_key``: the key of an ``openai:`` policy (None:
    ``OPENAI_API_KEY``). ``ray``: a Ray address (``local``, ``auto``, ``HOST:PORT``): each block is a Ray task
    (:func:`gizmo_gym.workers.run_in_ray`; ``cfg.workers`` is not used), the same episodes as a local run; not for
    an in-memory or ``openai:`` policy. An ``openai:`` policy named by ``cfg.policy`` runs ``cfg.served.concurrency`` episodes
    at once (:func:`trainers.served.run_served`); its transport failures stay in ``episodes`` (with
    ``transport_error``), outside the tables, and are counted in ``meta["transport_failures"]``.
    """
    cfg.validate()
    if policy is not None and cfg.workers != 1:
        raise ConfigError(f"workers: an in-memory policy runs in this process only (workers 1), got {cfg.workers}")
    if ray is not None and (policy is not None or is_served(cfg.policy)):
        raise ConfigError("--ray: an in-memory or openai: policy runs in this process only (drop --ray)")
    source = TaskSource(cfg.tasks, cfg.real, cfg.num, cfg.seed, cfg.first_task)
    shard = parse_shard(cfg.shard)
    blocks = [list(range(b, min(b + BLOCK, len(source)))) for b in range(0, len(source), BLOCK)]
    blocks = [b for i, b in enumerate(blocks) if shard.owns(i)]
    units = [(k, j) for b in blocks for k in b for j in range(len(cfg.initializers))]
    jr = Journal(journal, run_identity(cfg), overwrite) if journal is not None else None
    results: dict[tuple[int, int], dict | None] = {u: jr.done[u] for u in units if jr is not None and u in jr.done}
    resumed = len(results)
    t0 = time.perf_counter()
    from tqdm import tqdm

    bar = tqdm(total=len(units), initial=resumed, unit="episode", disable=not progress, file=sys.stderr)

    def finish(k: int, j: int, rec: dict | None) -> None:
        if rec is not None:
            rec["index"] = k
        if jr is not None:
            jr.append(k, j, rec)
        results[(k, j)] = rec
        bar.update(1)

    # the importable module's functions, not __main__'s: spawned workers must be able to unpickle them
    import trainers.evaluate as mod

    try:
        if policy is None and is_served(cfg.policy):
            from trainers.served import run_served

            cache: dict = {}
            run_served(cfg, [u for u in units if u not in results],
                       lambda k, j: _prepare(cfg, source, k, j, cache), finish, api_key=api_key)
        elif cfg.workers == 1 and ray is None:
            mod._worker_setup(cfg, policy)
            try:
                for u in units:
                    if u not in results:
                        finish(*mod._run_units([u])[0])
            finally:
                mod._WORKER["env"].close()
                mod._WORKER.clear()
        else:
            # a worker whose setup fails (e.g. an unknown policy) or that dies stops the run with that error
            from gizmo_gym.workers import run_in_processes

            jobs = [todo for b in blocks if (todo := [(k, j) for k in b for j in range(len(cfg.initializers))
                                                      if (k, j) not in results])]
            os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # inherited by the spawned workers
            if ray is not None:
                from gizmo_gym.workers import run_in_ray

                done = run_in_ray(mod._run_units, jobs, ray, setup=mod._worker_setup, setup_args=(cfg,),
                                  label=lambda job: f"block {job[0][0] // BLOCK} (tasks {job[0][0]}..{job[-1][0]})")
            else:
                done = run_in_processes(mod._run_units, jobs, cfg.workers, setup=mod._worker_setup, setup_args=(cfg,))
            for res in done:
                for k, j, rec in res:  # a block's episodes reach the journal when the block is done
                    finish(k, j, rec)
    finally:
        bar.close()
        if jr is not None:
            jr.close()
    wall = time.perf_counter() - t0
    episodes = [results[u] for u in units if results.get(u) is not None]
    meta = {"policy": cfg.policy + (" (images blanked)" if cfg.blank_images else ""), "tasks": source.name, "num_tasks": sum(map(len, blocks)), "config": asdict(cfg),
            "num_episodes": len(episodes), "wall_s": wall, "workers": cfg.workers, "hard": cfg.hard,
            "resumed_episodes": resumed, **({"ray": ray} if ray is not None else {}), **_episode_counts(episodes)}
    return {"meta": meta, "episodes": episodes}


def _episode_counts(episodes: list[dict]) -> dict:
    """``transport_failures`` (episodes left out of the tables) and, for a served policy, ``served``
    (requests, retries, tokens, latency: :func:`trainers.served.served_summary`)."""
    out: dict = {"transport_failures": int(sum("transport_error" in e for e in episodes))}
    summary = served_summary(episodes)
    if summary is not None:
        out["served"] = summary
    return out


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
          f"{', hard subset' if meta.get('hard') else ''}); {meta['wall_s']:.1f} s "
          + (f"as Ray tasks ({meta['ray']})." if meta.get("ray") else f"with {meta['workers']} worker(s).")
          + _served_line(meta), "", format_markdown(rows, meta["policy"], columns)]
    (out / "results.md").write_text("\n".join(md) + "\n")
    with open(out / "results.csv", "w", newline="") as f:
        csv.writer(f).writerows(csv_table(rows, meta["policy"]))
    if report:
        from trainers.report import write_report

        write_report(out, meta, rows, episodes)
    return rows


def _served_line(meta: dict) -> str:
    """The results.md note on transport failures and a served policy's requests (empty for the others)."""
    parts = []
    if meta.get("transport_failures"):
        parts.append(f" {meta['transport_failures']} episode(s) got no answer from the server (transport failures: "
                     "not scored, left out of the table).")
    s = meta.get("served")
    if s:
        tok = (f", {s['prompt_tokens']} prompt + {s['completion_tokens']} completion tokens"
               if s.get("prompt_tokens") is not None and s.get("completion_tokens") is not None else "")
        lat = f", mean latency {s['mean_latency_s']:.2f} s" if s.get("mean_latency_s") is not None else ""
        parts.append(f" Served: {s['requests']} requests ({s['retries']} retries){tok}{lat}, concurrency "
                     f"{meta['config'].get('served', {}).get('concurrency', 1)}.")
    return "".join(parts)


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
    meta.pop("served", None)
    meta.update(_episode_counts(episodes))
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
    p.add_argument("--policy", default=None, help="noop | random | expert | icp | icp-single | hf:PATH | openai:MODEL")
    p.add_argument("--num", type=int, default=None, help="number of tasks (default: all of a directory, 20 generated)")
    p.add_argument("--first-task", type=int, default=None, help="index (generated: seed) of the first task (default 0)")
    p.add_argument("--tasks", default=None, help="task directory or task-generation YAML (default: the env's generator)")
    p.add_argument("--real", default=None, help="'ycbv' (../shared/realdata/ycbv) or a directory of real tasks")
    p.add_argument("--initializer", default=None, help="comma-separated initializers (default: all four) or 'stored'")
    p.add_argument("--hard", action="store_true", default=None, help="only the hard subset (paper Table 6); default initializer any6d")
    p.add_argument("--workers", type=int, default=None, help="worker processes (results identical for any count)")
    p.add_argument("--ray", metavar="ADDRESS", default=None, help="run the blocks as Ray tasks on this cluster (auto, "
                   "HOST:PORT, or local: start a local instance); same episodes; --workers is not used")
    p.add_argument("--shard", type=shard_arg, default=None, help="I/N: only shard I of N (blocks of 8 tasks)")
    p.add_argument("--image-size", type=int, default=None, help="observation image size (small is fine for noop/random/expert/icp)")
    p.add_argument("--num-views", type=int, default=None, help="main views, 1..4")
    p.add_argument("--max-turns", type=int, default=None, help="turn budget (12)")
    p.add_argument("--seed", type=int, default=None, help="seed of initial poses and policies")
    p.add_argument("--report-samples", type=int, default=None, help="episodes shown turn by turn in report.html")
    p.add_argument("--blank-images", action="store_true", default=None,
                   help="replace every image the policy sees by a constant grey image (the blind control)")
    s = p.add_argument_group("served models (--policy openai:MODEL)")
    s.add_argument("--base-url", default=None, help="OpenAI-compatible API root, e.g. http://localhost:8000/v1 "
                   "(default: served.base_url, else OPENAI_BASE_URL)")
    s.add_argument("--api-key", default=None, help="API key (default: OPENAI_API_KEY; never written to the outputs)")
    s.add_argument("--concurrency", type=int, default=None, help="episodes in flight at once (1)")
    s.add_argument("--max-retries", type=int, default=None, help="retries of a transient failure per request (5)")
    s.add_argument("--request-timeout", type=float, default=None, help="seconds per request (120)")
    s.add_argument("--max-tokens", type=int, default=None, help="completion tokens per turn (256)")
    s.add_argument("--temperature", type=float, default=None, help="sampling temperature (0: greedy)")
    p.add_argument("--overwrite", action="store_true",
                   help=f"start over when --out holds the {JOURNAL_NAME} of another config (default: refuse)")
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
_SERVED_FLAGS = (("base_url", "base_url"), ("concurrency", "concurrency"), ("max_retries", "max_retries"),
                 ("request_timeout", "request_timeout"), ("max_tokens", "max_tokens"), ("temperature", "temperature"))


def config_from_args(a) -> EvalConfig:
    """An :class:`EvalConfig` from the YAML (if any) with the given flags on top (``--image-size``,
    ``--num-views``, ``--max-turns`` set ``env.*``; ``--base-url``, ``--concurrency``, ``--max-retries``,
    ``--request-timeout``, ``--max-tokens``, ``--temperature`` set ``served.*``; with no base URL given,
    ``OPENAI_BASE_URL``)."""
    cfg = EvalConfig.from_yaml(a.config) if a.config else EvalConfig()
    for flag, name in _RUN_FLAGS:
        v = getattr(a, flag)
        if v is not None:
            setattr(cfg, name, v)
    env = {name: getattr(a, flag) for flag, name in _ENV_FLAGS if getattr(a, flag) is not None}
    cfg.env = cfg.env.replace(**env)
    for flag, name in _SERVED_FLAGS:
        if getattr(a, flag) is not None:
            setattr(cfg.served, name, getattr(a, flag))
    if cfg.served.base_url is None and os.environ.get("OPENAI_BASE_URL"):
        cfg.served.base_url = os.environ["OPENAI_BASE_URL"]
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
        journal = Path(cfg.out) / JOURNAL_NAME
        result = evaluate(cfg, progress=not a.no_progress, journal=journal, overwrite=a.overwrite, api_key=a.api_key,
                          ray=a.ray)
        write_outputs(result, cfg.out, report=not a.no_report)
        journal.unlink(missing_ok=True)  # the outputs hold every episode now
        print((Path(cfg.out) / "results.md").read_text())
        return 0
    except (GizmoError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())

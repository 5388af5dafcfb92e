"""``OUT/manifest.json``: what a conversation set was written with, and a record of every finished shard.

The manifest holds the set's **fingerprint**: every input that changes the rows (the config, the env's
options included, the task source's content, the generator's version, the seed), not ``num``,
``workers`` or ``--shard``, which only choose which rows are written. ``expert.generate`` refuses to add
to a directory whose fingerprint differs (:class:`DatasetError` naming the differing fields), and records
each shard it finishes (conversation range, rows, bytes, SHA-256), so a resumed run can tell a finished
shard from a truncated, changed or stale one. Writers on one host update it under ``OUT/.lock``.

Example:
    >>> from expert.data_config import DataConfig
    >>> fingerprint_diff(fingerprint(DataConfig(seed=0)), fingerprint(DataConfig(seed=1, num=9)))
    ['config.seed: 0 -> 1']
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import os
from pathlib import Path

from gizmo_gym.errors import ConfigError, GizmoError, TaskError

__all__ = ["DatasetError", "GENERATOR_VERSION", "MANIFEST", "ROW_FIELDS", "fingerprint", "fingerprint_diff",
           "manifest_lock", "read_manifest", "shard_record", "verify_shard", "write_manifest"]

MANIFEST = "manifest.json"
GENERATOR_VERSION = 1
"""Version of the rows ``expert.generate`` writes; bump it with any change that changes them (the expert,
the injection, the conversation format, the Parquet schema), so sets written before cannot be resumed."""
ROW_FIELDS = ("initializers", "seed", "inject", "inject_prob", "inject_max", "history", "max_image_turns",
              "shard_size", "image_format")
"""``DataConfig`` fields besides ``env`` that change the rows or their layout in shards (``num`` and
``workers`` do not)."""


class DatasetError(GizmoError, ValueError):
    """A conversation set that cannot be used as asked: a directory written with another fingerprint or by
    something else, or a shard file that fails its check. The message names the directory or the file."""


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _task_source(env) -> dict:
    """The tasks' part of the fingerprint: the files' content (``env.tasks``) or the generator's config."""
    from gizmo_gym import tasks as T
    from gizmo_gym.tasks.format import TASK_SUFFIX

    if env.tasks is not None:
        p = Path(env.tasks)
        try:
            files = T.TaskSet(p).paths if p.is_dir() else [p]
        except TaskError as e:
            raise ConfigError(f"env.tasks: {e}") from None
        if not files:
            raise ConfigError(f"env.tasks: no task files (*{TASK_SUFFIX}) under {p}")
        h = hashlib.sha256()
        for f in files:
            h.update(f"{f.relative_to(p) if p.is_dir() else f.name}\0{_sha256(f)}\0".encode())
        return {"source": "files", "sha256": h.hexdigest()}
    try:
        cfg = T.TaskGenConfig.from_yaml(env.task_config) if env.task_config is not None else T.default_config()
    except TaskError as e:
        raise ConfigError(f"env.task_config: {e}") from None
    return {"source": "generated", "config": cfg.identity()}


def fingerprint(cfg) -> dict:
    """The fingerprint of a ``DataConfig`` (plain JSON data; see the module docstring).

    Raises:
        ConfigError: ``env.tasks`` or ``env.task_config`` cannot be read.
    """
    import gizmo_gym

    env = {k: v for k, v in dataclasses.asdict(cfg.env).items() if k not in ("tasks", "task_config")}
    rows = {"env": env, **{k: getattr(cfg, k) for k in ROW_FIELDS}}
    if cfg.env.image_history is not None and cfg.history == "full":
        rows["window_rows"] = "per_turn"  # expert.rollout.windowed_rows (sets written before had one row)
    fp = {"generator": GENERATOR_VERSION, "gizmo_gym": gizmo_gym.__version__, "config": rows, "tasks": _task_source(cfg.env)}
    return json.loads(json.dumps(fp))  # tuples -> lists, as read back from the file


_ABSENT = object()


def _show(v) -> str:
    if v is _ABSENT:
        return "(absent)"
    if isinstance(v, dict):
        return f"{{{len(v)} fields}}"
    text = repr(v)
    return text if len(text) <= 80 else text[:77] + "..."


def fingerprint_diff(old: dict, new: dict, prefix: str = "") -> list[str]:
    """``"field: old -> new"`` for every field where two fingerprints differ (dotted paths, sorted)."""
    out = []
    for k in sorted(set(old) | set(new)):
        a, b = old.get(k, _ABSENT), new.get(k, _ABSENT)
        if isinstance(a, dict) and isinstance(b, dict):
            out += fingerprint_diff(a, b, f"{prefix}{k}.")
        elif a != b:
            out.append(f"{prefix}{k}: {_show(a)} -> {_show(b)}")
    return out


@contextlib.contextmanager
def manifest_lock(out: str | os.PathLike):
    """Hold ``OUT/.lock`` (an exclusive ``flock``) while reading and rewriting the manifest."""
    import fcntl

    with open(Path(out) / ".lock", "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def read_manifest(out: str | os.PathLike) -> dict | None:
    """``OUT/manifest.json`` as a dict, or None if there is none.

    Raises:
        DatasetError: the file is not a JSON object.
    """
    p = Path(out) / MANIFEST
    if not p.is_file():
        return None
    try:
        man = json.loads(p.read_text())
    except (ValueError, UnicodeDecodeError) as e:
        raise DatasetError(f"{p}: not valid JSON ({e})") from None
    if not isinstance(man, dict):
        raise DatasetError(f"{p}: expected a JSON object")
    return _with_new_env_defaults(man)


def _with_new_env_defaults(man: dict) -> dict:
    """A manifest written before an env option existed reads as if it recorded that option at its default
    (the rows it holds were made with the behaviour the default keeps), so adding an option to ``EnvConfig``
    does not make older sets refuse to extend."""
    from gizmo_gym.env_config import EnvConfig

    env = man.get("fingerprint", {}).get("config", {}).get("env") if isinstance(man.get("fingerprint"), dict) else None
    if isinstance(env, dict):
        defaults = json.loads(json.dumps(dataclasses.asdict(EnvConfig())))
        for k, v in defaults.items():
            if k not in ("tasks", "task_config"):
                env.setdefault(k, v)
    return man


def write_manifest(out: str | os.PathLike, man: dict) -> None:
    """Write ``OUT/manifest.json`` atomically (call under ``manifest_lock``)."""
    p = Path(out) / MANIFEST
    tmp = p.with_name(f".{MANIFEST}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(man, indent=2, default=list))
    os.replace(tmp, p)


def shard_record(path: Path, start: int, stop: int, rows: int) -> dict:
    """The manifest's record of a finished shard: conversations ``[start, stop)``, its rows, bytes and SHA-256."""
    return {"start": start, "stop": stop, "rows": rows, "bytes": path.stat().st_size, "sha256": _sha256(path)}


def verify_shard(path: Path, record: dict | None = None, checksum: bool = True) -> None:
    """Check a shard file: a readable Parquet footer, and, if ``record`` (of ``shard_record``) is given, its
    size, row count and (``checksum``) SHA-256.

    Raises:
        DatasetError: naming the file and what is wrong.
    """
    import pyarrow.parquet as pq

    if record is not None and path.stat().st_size != record["bytes"]:
        raise DatasetError(f"{path}: {path.stat().st_size} bytes, but {MANIFEST} recorded {record['bytes']} "
                           "(truncated or changed)")
    try:
        rows = pq.read_metadata(path).num_rows
    except Exception as e:  # pyarrow raises ArrowInvalid / OSError for a file that is not Parquet
        raise DatasetError(f"{path}: not a readable Parquet file ({e})") from None
    if record is not None and rows != record["rows"]:
        raise DatasetError(f"{path}: {rows} rows, but {MANIFEST} recorded {record['rows']}")
    if record is not None and checksum and _sha256(path) != record["sha256"]:
        raise DatasetError(f"{path}: SHA-256 differs from the one {MANIFEST} recorded (the file was changed)")

"""Typed configs from YAML: one dataclass per entry point, every field documented, unknown keys rejected.

Used by every entry point's config (``expert.generate``, ``trainers.sft``, ``trainers.grpo``, ...).

``load_config(path, SFTRunConfig)`` reads a YAML mapping into the dataclass; nested dataclass fields take
nested mappings. A key the dataclass does not declare, or a value of the wrong type, raises
:class:`ConfigError` naming the field, so a typo in a config never silently falls back to a default.
"""

from __future__ import annotations

import dataclasses
import typing
from pathlib import Path

import yaml

from gizmo_gym.errors import ConfigError

__all__ = ["ConfigError", "check_int", "check_real", "is_int", "is_real", "from_dict", "load_config", "to_dict"]


def is_int(v) -> bool:
    import numpy as np

    return isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_))


def is_real(v) -> bool:
    import numpy as np

    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, (bool, np.bool_)) \
        and bool(np.isfinite(v))


def check_int(name: str, v, lo: int, hi: int | None = None, *, error=ConfigError, allowed: str | None = None) -> int:
    """``v`` as an ``int`` if it is an integer (Python or NumPy, not a bool) in ``[lo, hi]``; else raise ``error``
    ``"<name>: expected an integer from <lo> to <hi>, got <v>"`` (``hi`` None: no upper bound; ``allowed``
    replaces the "an integer ..." part). The one range check of every config and option.

    Example:
        >>> check_int("env.num_views", 2, 1, 4)
        2
        >>> check_int("workers", 0, 1)
        Traceback (most recent call last):
        ...
        gizmo_gym.errors.ConfigError: workers: expected an integer >= 1, got 0
    """
    if not (is_int(v) and lo <= v and (hi is None or v <= hi)):
        want = allowed or (f"an integer >= {lo}" if hi is None else f"an integer from {lo} to {hi}")
        raise error(f"{name}: expected {want}, got {v!r}")
    return int(v)


def check_real(name: str, v, lo: float, hi: float | None = None, *, lo_open: bool = False, hi_open: bool = False,
               error=ConfigError) -> float:
    """``v`` as a ``float`` if it is a finite number (not a bool) in the interval from ``lo`` to ``hi``
    (``lo_open`` / ``hi_open``: that end excluded; ``hi`` None: no upper bound); else raise ``error`` naming
    ``name`` and the interval.

    Example:
        >>> check_real("inject_prob", float("nan"), 0.0, 1.0)
        Traceback (most recent call last):
        ...
        gizmo_gym.errors.ConfigError: inject_prob: expected a finite number in [0.0, 1.0], got nan
    """
    ok = is_real(v) and (v > lo if lo_open else v >= lo) and (hi is None or (v < hi if hi_open else v <= hi))
    if not ok:
        if hi is None:
            want = f"a finite number {'>' if lo_open else '>='} {lo}"
        else:
            want = f"a finite number in {'(' if lo_open else '['}{lo}, {hi}{')' if hi_open else ']'}"
        raise error(f"{name}: expected {want}, got {v!r}")
    return float(v)


def _coerce(name: str, tp, value, base=None):
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(f"{name}: expected a mapping, got {type(value).__name__}")
        return from_dict(tp, value, prefix=f"{name}.", base=base if isinstance(base, tp) else None)
    if origin in (typing.Union, getattr(__import__("types"), "UnionType", None)):
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(name, a, value)
            except ConfigError as e:
                errors.append(str(e))
        raise ConfigError(f"{name}: {value!r} matches none of {tp}")
    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{name}: expected a list, got {type(value).__name__}")
        if origin is tuple and args and args[-1] is not Ellipsis:  # a fixed-length tuple
            if len(args) != len(value):
                raise ConfigError(f"{name}: expected {len(args)} values, got {len(value)}")
            return tuple(_coerce(f"{name}[{i}]", a, v) for i, (a, v) in enumerate(zip(args, value)))
        inner = args[0] if args else typing.Any
        out = [_coerce(f"{name}[{i}]", inner, v) for i, v in enumerate(value)]
        return tuple(out) if origin is tuple else out
    if origin is dict or tp is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{name}: expected a mapping, got {type(value).__name__}")
        return dict(value)
    if tp is typing.Any:
        return value
    if tp is float and isinstance(value, (int, float)) and not isinstance(value, bool):
        return float(value)
    if tp is float and isinstance(value, str):
        try:  # YAML 1.1 reads "1e-4" as a string
            return float(value)
        except ValueError:
            pass
    if tp in (int, str, bool) and isinstance(value, tp) and not (tp is int and isinstance(value, bool)):
        return value
    raise ConfigError(f"{name}: expected {getattr(tp, '__name__', tp)}, got {value!r}")


def _field_default(f: dataclasses.Field):
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return None if f.default is dataclasses.MISSING else f.default


def from_dict(cls, data: dict, prefix: str = "", base=None):
    """Build dataclass ``cls`` from a mapping, checking keys and types (see module docstring).

    A nested mapping fills in the field's own default: with ``env: EnvConfig(image_size=64)`` as a field's
    default, ``env: {ortho: false}`` in YAML keeps ``image_size: 64`` (it does not fall back to the class's
    defaults). ``base``: the instance whose values the keys of ``data`` replace (``None``: the class defaults).
    """
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(f"unknown config key(s) {', '.join(prefix + k for k in unknown)}; "
                          f"known: {', '.join(sorted(fields))}")
    kwargs = {}
    for k, v in data.items():
        inner = getattr(base, k) if base is not None else _field_default(fields[k]) if isinstance(v, dict) else None
        kwargs[k] = _coerce(prefix + k, hints[k], v, base=inner)
    try:
        return dataclasses.replace(base, **kwargs) if base is not None else cls(**kwargs)
    except TypeError as e:  # a required field is missing
        raise ConfigError(f"{prefix or cls.__name__}: {e}") from e


def load_config(path: str | Path, cls):
    """Read YAML file ``path`` into dataclass ``cls``.

    Args:
        path: a YAML file holding one mapping.
        cls: the run-config dataclass.

    Raises:
        ConfigError: the file is missing or not a mapping, or a key/value does not fit ``cls``.
    """
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file {path} does not exist")
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as e:
        raise ConfigError(f"{path}: not valid YAML ({e})") from e
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level")
    try:
        return from_dict(cls, data)
    except ConfigError as e:  # name the file: "configs/x.yaml: env.num_views: ..."
        raise ConfigError(f"{path}: {e}") from None


def to_dict(cfg) -> dict:
    """The config as plain data (for logging the hyperparameter table and writing ``config.yaml``)."""
    return dataclasses.asdict(cfg)

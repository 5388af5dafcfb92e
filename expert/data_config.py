"""``DataConfig``: the options of ``python -m expert.generate`` (``configs/data/*.yaml``).

The env's options are one nested :class:`gizmo_gym.env_config.EnvConfig` under ``env:``; the other fields
say which conversations to write and how.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field

from gizmo_gym.config import check_int, check_real
from gizmo_gym.env_config import EnvConfig
from gizmo_gym.errors import ConfigError
from gizmo_gym.sharding import SEED_STRIDE

__all__ = ["DataConfig", "HISTORY_MODES", "IMAGE_FORMATS", "SEED_MAX", "conversation_seed"]

HISTORY_MODES = ("full", "none")
IMAGE_FORMATS = ("png", "jpeg")
SEED_MAX = 2**31 - 2
"""Largest master seed: conversation seeds are taken mod ``2**31 - 1``, so a larger one would repeat a smaller one's set."""


def _show(value) -> str:
    return repr(list(value)) if isinstance(value, (list, tuple)) else repr(value)


@dataclass
class DataConfig:
    """Configuration of ``python -m expert.generate`` (YAML keys = field names; ``env:`` a mapping).

    Attributes:
        env: the env's options (``gizmo_gym.env_config.EnvConfig``): ``tasks`` (a directory of task files,
            cycled in order) or ``task_config`` (a ``TaskGenConfig`` YAML; tasks generated per
            conversation; both None = the embedded default), ``max_turns``, ``num_views``, ``aux_views``,
            ``ortho``, ``image_size``, ... ``env.initializer`` must stay null (``initializers`` picks it per
            conversation) and ``env.exclude_symmetric`` false (conversation ``i`` always gets task ``i``).
        initializers: initial-pose distributions (a non-empty list of ``random``, ``boxer``, ``any6d``,
            ``sam3d``), cycled over conversations.
        num: number of conversations, >= 0 (``--num`` overrides).
        seed: master seed, 0 to ``SEED_MAX``; conversation ``i`` uses seed ``seed * SEED_STRIDE + i``
            (``conversation_seed``).
        inject: enable DART error injection.
        inject_prob, inject_max: injection probability per eligible turn (0 to 1) and cap per trajectory (>= 0).
        history: ``"full"`` (one multi-turn conversation per trajectory) or ``"none"`` (each turn its own
            example: current observation only, target = the full remaining correction or ``stop``).
        max_image_turns: deprecated spelling of ``env.image_history`` (images of only the last N turns; None =
            all); when set, ``env.image_history`` takes its value (setting both to different values is an error).
        shard_size: conversations per Parquet shard (>= 1).
        image_format: ``"png"`` (lossless, compress level 1) or ``"jpeg"`` (quality 95, ~10x faster).
        workers: worker processes, >= 1 (``--workers`` overrides).
    """

    env: EnvConfig = field(default_factory=EnvConfig)
    initializers: tuple[str, ...] = ("random", "boxer", "any6d", "sam3d")
    num: int = 64
    seed: int = 0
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
        """Load and validate a config.

        Raises:
            ConfigError: an unknown key, a mistyped value or a value outside its range; the message starts
                with the file's path.
        """
        from gizmo_gym.config import load_config

        cfg = load_config(path, cls)
        try:
            return cfg.validate()
        except ConfigError as e:
            raise ConfigError(f"{path}: {e}") from None

    def validate(self) -> "DataConfig":
        """Check every field (the env's through ``EnvConfig.validate``; ``env.tasks`` and ``env.task_config``
        must exist); return ``self``.

        Raises:
            ConfigError: naming the field and what is allowed.
        """
        from gizmo_gym.tasks.initializers import ALL_INITIALIZERS

        if not isinstance(self.env, EnvConfig):
            raise ConfigError(f"env: expected an EnvConfig, got {type(self.env).__name__}")
        self.env.validate()
        if self.env.initializer is not None:
            raise ConfigError(f"env.initializer: must be null for expert data (the initializers field picks one per "
                              f"conversation), got {self.env.initializer!r}")
        if self.env.exclude_symmetric:
            raise ConfigError("env.exclude_symmetric: must be false for expert data (conversation i always gets task i)")
        inits = self.initializers
        if not isinstance(inits, (list, tuple)) or not inits or any(i not in ALL_INITIALIZERS for i in inits):
            raise ConfigError(f"initializers: expected a non-empty list of {list(ALL_INITIALIZERS)}, got {_show(inits)}")
        check_int("num", self.num, 0)
        check_int("seed", self.seed, 0, SEED_MAX)
        if not isinstance(self.inject, bool):
            raise ConfigError(f"inject: expected true or false, got {self.inject!r}")
        p = self.inject_prob
        if isinstance(p, bool) or not isinstance(p, (int, float)) or not 0.0 <= p <= 1.0:  # NaN fails the range
            raise ConfigError(f"inject_prob: expected a number from 0 to 1, got {p!r}")
        check_int("inject_max", self.inject_max, 0)
        if self.history not in HISTORY_MODES:
            raise ConfigError(f"history: expected one of {list(HISTORY_MODES)}, got {self.history!r}")
        if self.max_image_turns is not None:
            check_int("max_image_turns", self.max_image_turns, 1, allowed="an integer >= 1 or null")
            if self.env.image_history not in (None, self.max_image_turns):
                raise ConfigError(f"max_image_turns: {self.max_image_turns} contradicts env.image_history: "
                                  f"{self.env.image_history}; set only env.image_history")
            self.env = self.env.replace(image_history=self.max_image_turns)
        check_int("shard_size", self.shard_size, 1)
        if self.image_format not in IMAGE_FORMATS:
            raise ConfigError(f"image_format: expected one of {list(IMAGE_FORMATS)}, got {self.image_format!r}")
        check_int("workers", self.workers, 1)
        for name in ("tasks", "task_config"):
            path = getattr(self.env, name)
            if path is not None and not os.path.exists(path):
                raise ConfigError(f"env.{name}: no such file or directory: {path}")
        return self


def conversation_seed(cfg: DataConfig, i: int) -> int:
    """Seed of conversation ``i`` (its task, initial pose, injections and env reset): ``(seed * SEED_STRIDE
    + i) mod (2**31 - 1)``."""
    return (cfg.seed * SEED_STRIDE + i) % (2**31 - 1)

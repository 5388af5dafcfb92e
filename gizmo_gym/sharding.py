"""One ``--shard I/N`` for every job that splits work over processes or machines.

Task generation, expert data generation and evaluation all take ``--shard I/N``: work unit ``b`` (a block
of task seeds, a shard of conversations, a block of episodes) belongs to shard ``I`` when ``b % N == I``.
The split is deterministic by seed, so any scheduler (SLURM arrays, Ray, Kubernetes jobs) can run the
shards anywhere and the outputs merge by concatenation.

Example:
    >>> parse_shard("1/4")
    Shard(index=1, count=4)
    >>> [b for b in range(10) if parse_shard("1/4").owns(b)]
    [1, 5, 9]
    >>> parse_shard(None)
    Shard(index=0, count=1)
"""

from __future__ import annotations

import argparse
from typing import NamedTuple

from gizmo_gym.errors import ConfigError

__all__ = ["SEED_STRIDE", "Shard", "parse_shard", "shard_arg"]

SEED_STRIDE = 1_000_003
"""Prime stride between the seed streams of master seeds: work unit ``i`` of master seed ``s`` uses seed
``s * SEED_STRIDE + i`` (expert conversations; GRPO's replacement tasks start at ``(s + 1) * SEED_STRIDE``),
so two master seeds draw the same unit seeds only beyond a million units."""


class Shard(NamedTuple):
    """Shard ``index`` of ``count`` (``0 <= index < count``)."""

    index: int
    count: int

    def owns(self, unit: int) -> bool:
        """Whether work unit ``unit`` belongs to this shard (``unit % count == index``)."""
        return unit % self.count == self.index


def _parse(text) -> Shard:
    """``"I/N"`` as a ``Shard`` (``None`` or ``""``: ``0/1``); raises ``ValueError`` saying what is allowed
    (without a field name)."""
    if text is None or str(text).strip() == "":
        return Shard(0, 1)
    try:
        i, n = (int(x) for x in str(text).split("/"))
    except ValueError:
        raise ValueError(f"expected I/N (two integers, e.g. 0/4), got {text!r}") from None
    if n < 1 or not 0 <= i < n:
        raise ValueError(f"expected I/N with N >= 1 and 0 <= I < N, got {text!r}")
    return Shard(i, n)


def parse_shard(text: str | None, field: str = "shard") -> Shard:
    """Parse ``"I/N"`` (``None`` or ``""``: the whole job, ``0/1``).

    Raises:
        ConfigError: not two integers ``I/N`` with ``N >= 1`` and ``0 <= I < N`` (the message names ``field``).
    """
    try:
        return _parse(text)
    except ValueError as e:
        raise ConfigError(f"{field}: {e}") from None


def shard_arg(text: str) -> Shard:
    """``argparse`` type for ``--shard``: a bad value is a one-line usage error, not a traceback
    (argparse names the flag: ``argument --shard: expected I/N ...``)."""
    try:
        return _parse(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None

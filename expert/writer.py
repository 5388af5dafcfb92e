"""Conversation rows to Parquet shards: the column schema, image encoding and the atomic shard write.

A shard is written into its writer's own temporary directory ``OUT/.tmp/<pid>@<host>.<id>/`` and renamed
into ``OUT/data/`` when complete, so a killed run leaves no half-written shard where readers look
(``datasets`` skips hidden paths such as ``.tmp``), and two writers never share a temporary file. The
directory of a writer that died is removed by the next one on the same host (``clean_stale_temp``).
"""

from __future__ import annotations

import io
import os
import shutil
import socket
import time
import uuid
from pathlib import Path

import numpy as np

__all__ = ["TEMP_DIR", "clean_stale_temp", "encode_image", "features", "live_writers", "new_temp_dir", "shard_path",
           "write_shard"]

TEMP_DIR = ".tmp"
"""Directory under ``OUT`` holding the writers' temporary directories (hidden: ``datasets`` ignores it)."""

PNG_COMPRESS_LEVEL = 1
"""zlib level of PNG images (``image_format: png``): the fastest level that still compresses; lossless."""
JPEG_QUALITY = 95
"""Quality of JPEG images (``image_format: jpeg``): lossy, ~10x faster to encode than PNG (docs/data.md)."""


def shard_path(out: str | os.PathLike, shard: int) -> Path:
    """``OUT/data/shard-NNNNN.parquet``, the file of shard ``shard``."""
    return Path(out) / "data" / f"shard-{shard:05d}.parquet"


def encode_image(img: np.ndarray, fmt: str) -> bytes:
    """An ``(H, W, 3)`` uint8 image as PNG (``fmt="png"``) or JPEG (``"jpeg"``) bytes."""
    from PIL import Image

    buf = io.BytesIO()
    if fmt == "png":
        Image.fromarray(img).save(buf, format="PNG", compress_level=PNG_COMPRESS_LEVEL)
    else:
        Image.fromarray(img).save(buf, format="JPEG", quality=JPEG_QUALITY)
    return buf.getvalue()


def features():
    """The ``datasets.Features`` of a shard (docs/data.md, "Format")."""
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


def _host() -> str:
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in socket.gethostname()) or "host"


def new_temp_dir(out: str | os.PathLike) -> Path:
    """Create this process's temporary directory ``OUT/.tmp/<pid>@<host>.<id>`` (it marks a live writer)."""
    d = Path(out) / TEMP_DIR / f"{os.getpid()}@{_host()}.{uuid.uuid4().hex[:8]}"
    d.mkdir(parents=True)
    return d


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def _writer_state(d: Path) -> str:
    """``"live"``, ``"dead"`` (its process has exited) or ``"unknown"`` (another host, or not a writer's name)."""
    pid, sep, rest = d.name.partition("@")
    host = rest.rpartition(".")[0]
    if not sep or not pid.isdigit() or host != _host():
        return "unknown"
    return "live" if _pid_alive(int(pid)) else "dead"


def live_writers(out: str | os.PathLike, exclude: Path | None = None) -> list[str]:
    """Names of the temporary directories under ``OUT/.tmp`` whose writer runs on this host (``exclude`` aside)."""
    root = Path(out) / TEMP_DIR
    if not root.is_dir():
        return []
    return sorted(d.name for d in root.iterdir() if d != exclude and _writer_state(d) == "live")


def clean_stale_temp(out: str | os.PathLike) -> list[Path]:
    """Remove the temporary directories under ``OUT/.tmp`` of writers on this host that have exited (a
    live writer's, and other hosts', are left alone); return the removed paths."""
    root = Path(out) / TEMP_DIR
    removed = []
    if root.is_dir():
        for d in sorted(root.iterdir()):
            if _writer_state(d) == "dead":
                shutil.rmtree(d, ignore_errors=True) if d.is_dir() else d.unlink(missing_ok=True)
                removed.append(d)
    return removed


def write_shard(rows: list[dict], path: Path, fmt: str, timings: dict | None = None, tmp_dir: Path | None = None) -> None:
    """Write ``rows`` (of ``expert.rollout.rollout_conversation``) to the Parquet file ``path``, atomically:
    into ``tmp_dir`` (default: ``path``'s directory's hidden ``.tmp``), then renamed to ``path``.

    A row without ``turn`` (``history: full``) stores -1. If ``timings`` is given, the image-encoding
    seconds are added under ``encode images``.
    """
    import datasets as D

    feats = features()
    cols = {k: [] for k in feats}
    t_enc = 0.0
    for r in rows:
        for k in cols:
            if k == "images":
                t = time.perf_counter()
                cols[k].append([{"bytes": encode_image(np.asarray(im), fmt), "path": None} for im in r["images"]])
                t_enc += time.perf_counter() - t
            elif k == "messages":
                cols[k].append([{"role": m["role"], "content": [{"type": p["type"], "text": p.get("text")} for p in m["content"]],
                                 "train": m.get("train")} for m in r["messages"]])
            else:
                cols[k].append(r.get(k, -1 if k == "turn" else None))
    ds = D.Dataset.from_dict(cols, features=feats)
    tmp_dir = Path(tmp_dir) if tmp_dir is not None else path.parent / TEMP_DIR
    tmp_dir.mkdir(parents=True, exist_ok=True)
    tmp = tmp_dir / f"{path.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp"
    try:
        ds.to_parquet(str(tmp))
        os.replace(tmp, path)  # atomic: a shard file exists only when complete
    finally:
        tmp.unlink(missing_ok=True)
    if timings is not None:
        timings["encode images"] = timings.get("encode images", 0.0) + t_enc

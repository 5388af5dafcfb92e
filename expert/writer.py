"""Conversation rows to Parquet shards: the column schema, image encoding and the atomic shard write.

A shard is written to ``shard-NNNNN.parquet.tmp`` and renamed when complete, so a killed run leaves no
half-written shard (``expert.generate`` deletes the ``.tmp`` leftovers and skips finished shards).
"""

from __future__ import annotations

import io
import os
import time
from pathlib import Path

import numpy as np

__all__ = ["encode_image", "features", "shard_path", "write_shard"]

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


def write_shard(rows: list[dict], path: Path, fmt: str, timings: dict | None = None) -> None:
    """Write ``rows`` (of ``expert.rollout.rollout_conversation``) to the Parquet file ``path``, atomically.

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
    tmp = path.with_suffix(".parquet.tmp")
    ds.to_parquet(str(tmp))
    os.replace(tmp, path)  # atomic: a shard file exists only when complete
    if timings is not None:
        timings["encode images"] = timings.get("encode images", 0.0) + t_enc

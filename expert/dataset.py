"""Reading a generated conversation set back: ``load_conversations`` and an HTML ``write_preview``."""

from __future__ import annotations

import base64
import html
import io
import json
import os
from pathlib import Path

__all__ = ["load_conversations", "write_preview"]


def load_conversations(out: str | os.PathLike, checksum: bool = False):
    """The generated set as one ``datasets.Dataset`` (shards concatenated in order).

    Each shard is checked first (``expert.manifest.verify_shard``): its Parquet footer, and its size and row
    count against ``OUT/manifest.json``'s record where there is one; ``checksum=True`` also compares its SHA-256.

    Raises:
        FileNotFoundError: no shard under ``OUT/data``.
        DatasetError: a shard that fails its check (the message names the file).
    """
    import datasets as D

    from expert.manifest import read_manifest, verify_shard

    out = Path(out)
    files = sorted((out / "data").glob("shard-*.parquet"))
    if not files:
        raise FileNotFoundError(f"no shards under {out}/data")
    records = (read_manifest(out) or {}).get("shards", {})
    for f in files:
        verify_shard(f, records.get(f.name), checksum=checksum)
    return D.load_dataset("parquet", data_files=[str(f) for f in files], split="train")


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

"""Reading a generated conversation set back: ``load_conversations`` and an HTML ``write_preview``."""

from __future__ import annotations

import base64
import html
import io
import json
import os
from pathlib import Path

__all__ = ["load_conversations", "write_preview"]


def load_conversations(out: str | os.PathLike):
    """The generated set as one ``datasets.Dataset`` (shards concatenated in order)."""
    import datasets as D

    files = sorted(str(p) for p in (Path(out) / "data").glob("shard-*.parquet"))
    if not files:
        raise FileNotFoundError(f"no shards under {out}/data")
    return D.load_dataset("parquet", data_files=files, split="train")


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

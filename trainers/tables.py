"""The results table of an evaluation run: rows from episode records, cells, and the table as Markdown,
HTML or CSV (one loop over the rows, three renderings).

``table_rows(episodes)`` summarizes the scored episodes (:func:`scored_episodes`: all but a served policy's
transport failures) per initializer (and per data set) into a "before
refinement" row (the initial poses) and an "after" row (the final poses); :data:`COLUMNS` say which keys
of a row the table shows and how each is printed (:func:`format_cell`). Pure functions: no files.
"""

from __future__ import annotations

import html
from collections.abc import Iterator

import numpy as np

from gizmo_gym.metrics import add_sb_success

__all__ = [
    "COLUMNS", "HARD_COLUMNS", "CSV_KEYS", "ADD_SB_THRESHOLDS", "ROT_AT_DEG", "BEFORE_LABEL", "summarize", "table_rows",
    "format_cell", "table_lines", "markdown_table", "html_table", "format_markdown", "format_html", "csv_table",
    "combined_markdown", "scored_episodes",
]

#: (key, header) of the results table, in order.
COLUMNS = (
    ("n", "n"), ("add_sb_m", "ADD-SB (m)"), ("add_sb_at_0.1", "@0.1"), ("add_sb_at_0.05", "@0.05"),
    ("add_sb_at_0.01", "@0.01"), ("iou_3d", "3D IoU"), ("giou_3d", "GIoU"), ("rot_err_deg", "rot. err. (°, asym.)"),
    ("rot_at_5", "Rot@5° (asym.)"), ("mean_turns", "turns"), ("stop_rate", "stop"), ("invalid_rate", "invalid"),
    ("mean_reward", "reward"),
)
#: The paper's Table 6 columns (hard subset).
HARD_COLUMNS = (
    ("n", "n"), ("add_sb_m", "ADD-SB (m)"), ("add_sb_at_0.05", "@0.05"), ("add_sb_at_0.01", "@0.01"),
    ("iou_3d", "3D IoU"), ("rot_err_deg", "rot. err. (°)"), ("rot_at_5", "Rot@5°"), ("mean_turns", "turns"),
)
#: Keys of ``results.csv``: the table's columns, then the statistics only the files hold.
CSV_KEYS = tuple(k for k, _ in COLUMNS) + ("add_sb_median_m", "add_sb_true_m", "rot_err_median_deg", "n_asym")
#: The ``k`` of the ADD-SB@k columns (fractions of the diameter).
ADD_SB_THRESHOLDS = (0.1, 0.05, 0.01)
#: Rotation error bound of Rot@5° (degrees).
ROT_AT_DEG = 5.0
#: Label of the rows scored at the initial poses.
BEFORE_LABEL = "before refinement"
_PERCENT = {"add_sb_at_0.1", "add_sb_at_0.05", "add_sb_at_0.01", "rot_at_5", "stop_rate", "invalid_rate"}


def summarize(metrics: list[dict], symmetric: list[bool], episodes: list[dict] | None = None) -> dict:
    """One table row from per-episode metric dicts (and, for the "after" row, the episode records).

    ADD-SB@k is the fraction with ``add_sb_rel < k`` (``gizmo_gym.metrics.add_sb_success``); rotation error
    and Rot@5° use the asymmetric objects only (None when there are none); turns, stop rate, invalid rate
    (invalid actions / actions) and reward are None for the "before" row.
    """
    n = len(metrics)
    if n == 0:
        return {"n": 0}
    add = np.array([m["add_sb_m"] for m in metrics])
    rel = np.array([m["add_sb_rel"] for m in metrics])  # ADD-SB over the diameter: the diameter is 1 here
    rot = np.array([m["rotation_error_deg"] for m, s in zip(metrics, symmetric) if not s])
    row = {
        "n": n, "add_sb_m": float(add.mean()), "add_sb_median_m": float(np.median(add)),
        "add_sb_true_m": float(np.mean([m["add_sb_true_m"] for m in metrics])),
        **{f"add_sb_at_{k}": float(add_sb_success(rel, 1.0, k).mean()) for k in ADD_SB_THRESHOLDS},
        "iou_3d": float(np.mean([m["iou_3d"] for m in metrics])),
        "giou_3d": float(np.mean([m["giou_3d"] for m in metrics])),
        "n_asym": int(len(rot)),
        "rot_err_deg": float(rot.mean()) if len(rot) else None,
        "rot_err_median_deg": float(np.median(rot)) if len(rot) else None,
        "rot_at_5": float((rot <= ROT_AT_DEG).mean()) if len(rot) else None,
        "mean_turns": None, "stop_rate": None, "invalid_rate": None, "mean_reward": None,
    }
    if episodes is not None:
        n_actions = sum(e["turns"] for e in episodes)
        row.update(
            mean_turns=float(np.mean([e["turns"] for e in episodes])),
            stop_rate=float(np.mean([e["stopped"] for e in episodes])),
            invalid_rate=float(sum(e["invalid_actions"] for e in episodes) / max(n_actions, 1)),
            mean_reward=float(np.mean([e["reward"] for e in episodes])),
        )
    return row


def scored_episodes(episodes: list[dict]) -> list[dict]:
    """The episodes that count in the tables: all but those whose record holds ``transport_error`` (a served
    policy's request that got no answer: not the model's failure, so not scored)."""
    return [e for e in episodes if "transport_error" not in e]


def _before_after(eps: list[dict]) -> dict:
    sym = [e["symmetric"] for e in eps]
    return {"before": summarize([e["initial_metrics"] for e in eps], sym),
            "after": summarize([e["final_metrics"] for e in eps], sym, eps)}


def table_rows(episodes: list[dict]) -> dict:
    """``{initializer: {"before", "after", "datasets": {name: {"before", "after"}}}}`` from episode records
    (transport failures left out: :func:`scored_episodes`)."""
    episodes = scored_episodes(episodes)
    out: dict = {}
    for name in dict.fromkeys(e["initializer"] for e in episodes):
        eps = [e for e in episodes if e["initializer"] == name]
        entry = _before_after(eps)
        entry["datasets"] = {d: _before_after([e for e in eps if e["dataset"] == d])
                             for d in sorted({e["dataset"] for e in eps})}
        out[name] = entry
    return out


def format_cell(key: str, v) -> str:
    """A table cell: ``–`` for None, percentages for the rates, 4 decimals for ADD-SB (m), else 2 or 3."""
    if v is None:
        return "–"
    if key == "n":
        return str(v)
    if key in _PERCENT:
        return f"{100 * v:.1f}%"
    if key == "add_sb_m":
        return f"{v:.4f}"
    if key in ("rot_err_deg", "mean_turns"):
        return f"{v:.2f}"
    return f"{v:.3f}"


def table_lines(rows: dict, policy: str, per_dataset: bool = True,
                min_datasets: int = 2) -> Iterator[tuple[str, str, str, str, dict]]:
    """Every line of the results table in order: ``(initializer, dataset, which, label, row)``.

    Per initializer the overall group (dataset ``all``), then, when ``per_dataset`` and the set has at least
    ``min_datasets`` data sets, one group per data set; each group is the ``before`` row (label
    :data:`BEFORE_LABEL`) then the ``after`` row (label ``policy``).
    """
    for init, entry in rows.items():
        groups = [("all", entry)]
        if per_dataset and len(entry["datasets"]) >= min_datasets:
            groups += list(entry["datasets"].items())
        for ds, g in groups:
            for which, label in (("before", BEFORE_LABEL), ("after", policy)):
                yield init, ds, which, label, g[which]


def markdown_table(header: list[str], body: list[list[str]]) -> str:
    """A Markdown table of text cells."""
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return "\n".join(lines + ["| " + " | ".join(cells) + " |" for cells in body])


def html_table(header: list[str], body: list[tuple[list[str], str | None]]) -> str:
    """An HTML table of text cells (escaped); each body row is ``(cells, css class or None)``."""
    head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
    out = [f"<table><tr>{head}</tr>"]
    for cells, cls in body:
        attr = f' class="{cls}"' if cls else ""
        out.append(f"<tr{attr}>" + "".join(f"<td>{html.escape(c)}</td>" for c in cells) + "</tr>")
    out.append("</table>")
    return "\n".join(out)


def _results_body(rows: dict, policy: str, columns, per_dataset: bool) -> list[tuple[list[str], str]]:
    return [([init, ds, label] + [format_cell(k, row.get(k)) for k, _ in columns], which)
            for init, ds, which, label, row in table_lines(rows, policy, per_dataset)]


def format_markdown(rows: dict, policy: str, columns=COLUMNS, per_dataset: bool = True) -> str:
    """The results table: per initializer a "before refinement" row and the policy's row, overall and
    (when the set has several data sets) per data set."""
    header = ["initializer", "dataset", "row"] + [h for _, h in columns]
    return markdown_table(header, [cells for cells, _ in _results_body(rows, policy, columns, per_dataset)])


def format_html(rows: dict, policy: str, columns=COLUMNS, per_dataset: bool = True) -> str:
    """The table of :func:`format_markdown` as HTML; the policy's rows have class ``after``."""
    header = ["initializer", "dataset", "row"] + [h for _, h in columns]
    body = [(cells, "after" if which == "after" else None)
            for cells, which in _results_body(rows, policy, columns, per_dataset)]
    return html_table(header, body)


def csv_table(rows: dict, policy: str) -> list[list]:
    """``results.csv`` as rows of values: a header, then every group (overall and each data set, even a
    single one) with the :data:`CSV_KEYS` (None as an empty cell)."""
    out: list[list] = [["initializer", "dataset", "row", *CSV_KEYS]]
    for init, ds, _, label, row in table_lines(rows, policy, min_datasets=1):
        out.append([init, ds, label] + ["" if row.get(k) is None else row[k] for k in CSV_KEYS])
    return out


def _run_label(meta: dict) -> str:
    n = meta.get("transport_failures") or 0
    return meta["policy"] + (f" ({n} transport failure{'s' if n != 1 else ''} not scored)" if n else "")


def combined_markdown(runs: list[dict], columns=None) -> str:
    """One table over several runs (``results.json`` contents) on the same tasks: per initializer the
    "before refinement" row once, then one row per policy (overall rows only; a run with transport failures
    says how many after its name)."""
    hard = any(r["meta"].get("hard") for r in runs)
    columns = columns or (HARD_COLUMNS if hard else COLUMNS)
    body = []
    for init in dict.fromkeys(i for r in runs for i in r["initializers"]):
        have = [r for r in runs if init in r["initializers"]]
        labelled = [(BEFORE_LABEL, have[0]["initializers"][init]["before"])]
        labelled += [(_run_label(r["meta"]), r["initializers"][init]["after"]) for r in have]
        body += [[init, label] + [format_cell(k, row.get(k)) for k, _ in columns] for label, row in labelled]
    return markdown_table(["initializer", "policy"] + [h for _, h in columns], body)

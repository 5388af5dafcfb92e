"""Error statistics of a task set: the four initializers against the targets, and the asset mismatch.

``initializer_statistics`` draws, for every task and every initializer, one initial pose (seeded by the
task's position and the initializer) and measures it against the hidden target with ``gizmo_gym.metrics``:
rotation error (degrees, minimised over the task's symmetry), translation error / target diagonal,
log-scale error (worst axis), 3D IoU, and ADD-SB of the asset at ``x0`` vs at ``x*`` over the diameter.
``mismatch_statistics`` measures, per mismatch kind, how far the asset placed at ``x*`` is from the true
object's surface (ADD-SB in metres and relative to the diameter), i.e. the error a perfect policy keeps.
"""

from __future__ import annotations

from typing import Iterable

import numpy as np

from gizmo_gym.metrics import add_sb, box_iou_3d, diameter, log_scale_error, rotation_error_deg, translation_error_rel
from gizmo_gym.pose import transform_points
from gizmo_gym.tasks.format import Task
from gizmo_gym.tasks.initializers import INITIALIZERS, InitializerConfig
from gizmo_gym.tasks.meshes import sample_surface
from gizmo_gym.tasks.initializers import initial_pose_for_task

__all__ = ["initializer_statistics", "mismatch_statistics", "set_statistics", "format_statistics"]

_INIT_METRICS = ("rotation_error_deg", "translation_error_rel", "log_scale_error", "iou_3d", "add_sb_rel")


def _asset_samples(task: Task, n: int = 2000) -> np.ndarray:
    """Uniform surface samples of the canonical asset (fixed seed: the same samples for every initializer)."""
    return sample_surface(task.asset_vertices, task.asset_faces, n, np.random.default_rng(0))


def _summary(values: np.ndarray) -> dict:
    v = np.asarray(values, dtype=np.float64)
    return {"median": float(np.median(v)), "mean": float(v.mean()), "p10": float(np.percentile(v, 10)), "p90": float(np.percentile(v, 90))}


def initializer_statistics(tasks: Iterable[Task], initializers=INITIALIZERS, seed: int = 0,
                           config: InitializerConfig | None = None) -> dict:
    """Per initializer: summaries (median, mean, p10, p90) of each metric, plus Rot@30 and IoU>0.25 rates."""
    per = {name: {m: [] for m in _INIT_METRICS} for name in initializers}
    for k, task in enumerate(tasks):
        samples = _asset_samples(task)
        at_target = transform_points(task.target, samples)
        diam = diameter(at_target)
        for j, name in enumerate(initializers):
            x0 = initial_pose_for_task(task, name, np.random.default_rng([seed, k, j]), config)
            r = per[name]
            r["rotation_error_deg"].append(rotation_error_deg(x0.rotation, task.target.rotation, task.symmetry))
            r["translation_error_rel"].append(translation_error_rel(x0.center, task.target.center, task.target.size))
            r["log_scale_error"].append(log_scale_error(x0.size, task.target.size))
            r["iou_3d"].append(box_iou_3d(x0, task.target))
            r["add_sb_rel"].append(add_sb(transform_points(x0, samples), at_target) / diam)
    out = {}
    for name, r in per.items():
        if not r["rotation_error_deg"]:
            continue
        out[name] = {m: _summary(v) for m, v in r.items()}
        out[name]["rot_at_30"] = float(np.mean(np.asarray(r["rotation_error_deg"]) <= 30))
        out[name]["iou_above_0.25"] = float(np.mean(np.asarray(r["iou_3d"]) > 0.25))
        out[name]["n"] = len(r["iou_3d"])
    return out


def mismatch_statistics(tasks: Iterable[Task]) -> dict:
    """Per mismatch kind: count and summaries of ADD-SB(asset at x*, true surface) in m and / diameter."""
    per: dict[str, dict[str, list]] = {}
    for task in tasks:
        at_target = transform_points(task.target, _asset_samples(task))
        true = task.object_points.astype(np.float64)
        d = add_sb(at_target, true)
        r = per.setdefault(task.mismatch, {"add_sb_m": [], "add_sb_rel": []})
        r["add_sb_m"].append(d)
        r["add_sb_rel"].append(d / diameter(true))
    return {k: {"n": len(v["add_sb_m"]), **{m: _summary(x) for m, x in v.items()}} for k, v in sorted(per.items())}


def set_statistics(tasks, initializers=INITIALIZERS, seed: int = 0) -> dict:
    """Both statistics plus the set's composition (datasets, categories, frames per task)."""
    tasks = list(tasks)
    comp: dict[str, int] = {}
    for t in tasks:
        comp[t.dataset] = comp.get(t.dataset, 0) + 1
    return {
        "num_tasks": len(tasks),
        "datasets": comp,
        "num_categories": len({t.category for t in tasks}),
        "frames_per_task": _summary([len(t.frames) for t in tasks]) if tasks else None,
        "initializers": initializer_statistics(tasks, initializers, seed),
        "mismatch": mismatch_statistics(tasks),
    }


def format_statistics(stats: dict) -> str:
    """Markdown tables of ``set_statistics``' output (medians, with p10-p90 in brackets)."""
    lines = [f"tasks: {stats['num_tasks']}  datasets: {stats['datasets']}  categories: {stats['num_categories']}", ""]
    lines.append("| initializer | rot. err. (deg) | trans. err. / diag | log-scale err. | 3D IoU | ADD-SB / diam | Rot@30 | IoU>0.25 |")
    lines.append("|---|---|---|---|---|---|---|---|")
    for name, s in stats["initializers"].items():
        cells = [f"{s[m]['median']:.3g} [{s[m]['p10']:.3g}-{s[m]['p90']:.3g}]" for m in _INIT_METRICS]
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {s['rot_at_30']:.0%} | {s['iou_above_0.25']:.0%} |")
    lines += ["", "| mismatch | n | ADD-SB (mm) vs true surface | ADD-SB / diam |", "|---|---|---|---|"]
    for kind, s in stats["mismatch"].items():
        m, r = s["add_sb_m"], s["add_sb_rel"]
        lines.append(f"| {kind} | {s['n']} | {1000 * m['median']:.2f} [{1000 * m['p10']:.2f}-{1000 * m['p90']:.2f}] | "
                     f"{r['median']:.3f} [{r['p10']:.3f}-{r['p90']:.3f}] |")
    return "\n".join(lines)

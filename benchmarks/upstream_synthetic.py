"""The synthetic comparisons of ``docs/results.md`` ("Upstream"), measured on captures with ground truth.

1. Keyframes: per scene and similarity threshold, Eq. 1 keyframes (``upstream.keyframes.select_keyframes``)
   against temporal uniform sampling with the same count; for each set, its coverage (fraction of all
   frames' sampled points covisible with a keyframe, on held-out points: sampling seed 1) and worst-frame
   coverage, and the detection mAP / AP@25 / AP@50 of the scene graph parsed from it (same detector,
   same seed, everything else equal).
2. The loop: on the Eq. 1 parse at the config's threshold, the expert placing every asset against noop
   placement (assets left at their representative boxes): scene F-Score @0.1 m (and @``fine_fscore_m``),
   scene Chamfer (squared, both directions summed), the same three on matched objects only (placement
   without detection errors), BBox IoU, object CD / F-Score.

Means over scenes are reported with the per-scene rows in the JSON. Usage (from the repository root; or
``python benchmarks/upstream_synthetic.py ...``)::

    python -m benchmarks.upstream_synthetic --config configs/upstream/synthetic.yaml --thresholds 0.5,0.6,0.7 \\
        --out benchmarks/results/upstream_synthetic.json
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from gizmo_gym.config import to_dict
from upstream import keyframes as kf
from upstream.config import load_run_config
from upstream.parse import parse_capture
from upstream.run import load_scenes, make_detector, object_nodes, run_scene
from upstream.scene_metrics import detection_metrics

__all__ = ["keyframe_rows", "loop_rows", "keyframe_table", "loop_table", "main"]

ROOT = Path(__file__).resolve().parents[1]


def _det(scene, graph) -> dict:
    nodes = object_nodes(graph)
    return detection_metrics([n.box for n in nodes], [n.score for n in nodes], [o.box for o in scene.truth.objects])


def keyframe_rows(scene, config, thresholds) -> list[dict]:
    """One row per threshold for one scene (module docstring, part 1)."""
    cap = scene.capture
    p = config.parse
    index = kf.CoverageIndex(cap.depths, cap.intrinsics, cap.poses, delta=p.delta, seed=1)
    rows = []
    for thr in thresholds:
        t0 = time.perf_counter()
        geo = kf.select_keyframes(cap.depths, cap.intrinsics, cap.poses, delta=p.delta, lam=p.lam, tau=p.tau,
                                  threshold=thr)
        sel_s = time.perf_counter() - t0
        uni = kf.uniform_keyframes(len(cap), len(geo))
        row = {"capture": cap.name, "threshold": thr, "n_keyframes": len(geo), "select_s": sel_s,
               "geo_keyframes": geo, "uniform_keyframes": uni}
        for name, keys in (("geo", geo), ("uniform", uni)):
            cov = index.evaluate(keys)
            graph = parse_capture(cap, make_detector(scene, config), replace(p, threshold=thr), keyframes=keys)
            d = _det(scene, graph)
            row.update({f"{name}_coverage": cov.mean, f"{name}_worst": cov.worst, f"{name}_map": d["map"],
                        f"{name}_ap25": d["ap25"], f"{name}_ap50": d["ap50"],
                        f"{name}_objects": len(object_nodes(graph))})
        rows.append(row)
    return rows


def loop_rows(scene, config) -> list[dict]:
    """Expert and noop placement on one parse of the scene (module docstring, part 2)."""
    t0 = time.perf_counter()
    graph = parse_capture(scene.capture, make_detector(scene, config), config.parse)
    parse_s = time.perf_counter() - t0
    out = []
    for policy in ("expert", "noop"):
        rec = run_scene(scene, policy, config, graph=graph)
        rec["times"]["parse_s"] = parse_s
        out.append(rec)
    return out


def _mean(rows, key):
    vals = [r[key] for r in rows if r[key] is not None and np.isfinite(r[key])]
    return float(np.mean(vals)) if vals else float("nan")


def keyframe_table(rows, thresholds) -> str:
    head = ("| threshold | keyframes (mean) | coverage Eq. 1 | coverage uniform | worst Eq. 1 | worst uniform "
            "| mAP Eq. 1 | mAP uniform | AP@25 Eq. 1 | AP@25 uniform | AP@50 Eq. 1 | AP@50 uniform |\n"
            "|---|---|---|---|---|---|---|---|---|---|---|---|\n")
    lines = []
    for thr in thresholds:
        r = [x for x in rows if x["threshold"] == thr]
        vals = [_mean(r, k) for k in ("geo_coverage", "uniform_coverage", "geo_worst", "uniform_worst", "geo_map",
                                      "uniform_map", "geo_ap25", "uniform_ap25", "geo_ap50", "uniform_ap50")]
        lines.append(f"| {thr:.2f} | {_mean(r, 'n_keyframes'):.1f} | " + " | ".join(f"{v:.4f}" for v in vals) + " |")
    return head + "\n".join(lines) + "\n"


LOOP_KEYS = ("fscore", "fscore_fine", "cd_m2", "fscore_matched", "fscore_fine_matched", "cd_m2_matched", "bbox_iou",
             "object_cd", "object_fscore")


def loop_table(records) -> str:
    head = ("| placement | scene F-Score @0.1 m | scene F-Score @2 cm | scene CD (m²) | matched F @0.1 m | matched F @2 cm "
            "| matched CD (m²) | BBox IoU | object CD | object F-Score | mean final 3D IoU (matched) |\n"
            "|---|---|---|---|---|---|---|---|---|---|---|\n")
    lines = []
    for policy in ("expert", "noop"):
        recs = [r for r in records if r["policy"] == policy]
        ms = [r["metrics"] for r in recs]
        ious = [o["iou_final"] for r in recs for o in r["objects"] if o["iou_final"] is not None]
        vals = [_mean(ms, k) for k in LOOP_KEYS]
        lines.append(f"| {policy} | " + " | ".join(f"{v:.4f}" for v in vals) + f" | {np.mean(ious):.4f} |")
    return head + "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.upstream_synthetic", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default=str(ROOT / "configs" / "upstream" / "synthetic.yaml"))
    ap.add_argument("--capture", default="synthetic", help="synthetic | synthetic:I | synthetic:I-J")
    ap.add_argument("--thresholds", default="0.5,0.6,0.7", help="comma-separated Eq. 1 thresholds")
    ap.add_argument("--out", default=None, help="write every row as JSON here")
    args = ap.parse_args(argv)
    config = load_run_config(args.config)
    thresholds = [float(x) for x in args.thresholds.split(",")]
    kf_rows, loop_recs, cap_s = [], [], []
    specs = [f"synthetic:{i}" for i in config.scenes] if args.capture == "synthetic" else [args.capture]
    for spec in specs:  # one capture in memory at a time
        t0 = time.perf_counter()
        scenes = load_scenes(spec, config)
        cap_s.append(time.perf_counter() - t0)
        for scene in scenes:
            kf_rows += keyframe_rows(scene, config, thresholds)
            loop_recs += loop_rows(scene, config)
            print(f"{scene.capture.name}: {len(scene.truth.objects)} objects; keyframes "
                  + ", ".join(f"{r['threshold']:.2f}->{r['n_keyframes']}" for r in kf_rows[-len(thresholds):]), flush=True)
    print(keyframe_table(kf_rows, thresholds))
    print(loop_table(loop_recs))
    if args.out:
        Path(args.out).write_text(json.dumps({"config": to_dict(config), "thresholds": thresholds,
                                              "capture_s": cap_s, "keyframes": kf_rows, "loop": loop_recs},
                                             indent=1, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

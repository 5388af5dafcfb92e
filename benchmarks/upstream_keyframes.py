"""Geometry-aware keyframes (Eq. 1) against temporal uniform sampling on a real posed RGB-D sequence.

For each similarity threshold: the number of keyframes Eq. 1 keeps and the time it takes; the coverage
(fraction of all frames' sampled points covisible with a keyframe) and worst-frame coverage of that
set and of uniform sampling with the same count; and the smallest uniform count that reaches the
geometry-aware coverage. Coverage is measured on points sampled with a different seed than the ones
the selection saw (held-out points).

Timings are medians of ``--repeats`` runs. The baseline, measured in the same run, is the naive way to
apply Eq. 1: build the full N x N similarity matrix (``similarity_matrix``, every ordered pair) and run
the same traversal on it; it gives the same keyframes (checked per row), and ``select / matrix`` is the
incremental selection's time as a fraction of it. The time to read the depth files is printed as a
second reference.

Usage (from the repository root; or ``python benchmarks/upstream_keyframes.py ...``)::

    python -m benchmarks.upstream_keyframes --root ../shared/realdata/7scenes --out docs/upstream_keyframes_7scenes.json
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from upstream import keyframes as kf
from upstream.capture import load_7scenes

__all__ = ["compare", "traverse", "main"]


def _median_time(fn, repeats: int) -> tuple[float, object]:
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times)), out


def traverse(similarity: np.ndarray, threshold: float) -> list[int]:
    """The keyframe traversal of Eq. 1 on a precomputed (N, N) similarity matrix (the naive baseline)."""
    keep = [0]
    for i in range(1, len(similarity)):
        if (similarity[i, keep] < threshold).all():
            keep.append(i)
    return keep


def compare(capture, thresholds, *, delta=kf.DEFAULT_DELTA_M, lam=kf.DEFAULT_LAMBDA, tau=kf.DEFAULT_TAU,
            n_points=kf.DEFAULT_N_POINTS, eval_seed=1, repeats=3) -> list[dict]:
    """One row per threshold comparing Eq. 1 keyframes with uniform sampling and the selection time with
    the full-matrix baseline (see module docstring)."""
    index = kf.CoverageIndex(capture.depths, capture.intrinsics, capture.poses, delta=delta,
                             n_points=n_points, seed=eval_seed)
    n = len(capture)
    matrix_s, sim = _median_time(lambda: kf.similarity_matrix(capture.depths, capture.intrinsics, capture.poses,
                                                              delta=delta, lam=lam, tau=tau, n_points=n_points),
                                 repeats)
    uniform_cov = {}

    def uni(k):
        if k not in uniform_cov:
            uniform_cov[k] = index.evaluate(kf.uniform_keyframes(n, k))
        return uniform_cov[k]

    rows = []
    for thr in thresholds:
        sec, keys = _median_time(lambda: kf.select_keyframes(capture.depths, capture.intrinsics, capture.poses,
                                                             delta=delta, lam=lam, tau=tau, threshold=thr,
                                                             n_points=n_points), repeats)
        trav_s, matrix_keys = _median_time(lambda: traverse(sim, thr), repeats)
        geo = index.evaluate(keys)
        same = uni(len(keys))
        need_mean = next((k for k in range(1, n + 1) if uni(k).mean >= geo.mean), None)
        need_worst = next((k for k in range(1, n + 1) if uni(k).worst >= geo.worst), None)
        rows.append({
            "threshold": thr, "n_keyframes": len(keys), "select_s": sec,
            "matrix_s": matrix_s + trav_s, "select_over_matrix": sec / (matrix_s + trav_s),
            "same_as_matrix": matrix_keys == keys,
            "geo_coverage": geo.mean, "geo_worst": geo.worst,
            "uniform_coverage": same.mean, "uniform_worst": same.worst,
            "uniform_k_for_coverage": need_mean, "uniform_k_for_worst": need_worst,
            "keyframes": keys,
        })
    return rows


def to_markdown(rows: list[dict]) -> str:
    """The comparison as a markdown table."""
    head = ("| threshold | keyframes (Eq. 1) | select time (s) | full matrix (s) | select / matrix | coverage Eq. 1 "
            "| coverage uniform | worst Eq. 1 | worst uniform | uniform k for same coverage | uniform k for same worst |\n"
            "|---|---|---|---|---|---|---|---|---|---|---|\n")
    lines = [
        f"| {r['threshold']:.2f} | {r['n_keyframes']} | {r['select_s']:.2f} | {r['matrix_s']:.2f} | "
        f"{r['select_over_matrix']:.3f}{'' if r['same_as_matrix'] else ' (keyframes differ!)'} | {r['geo_coverage']:.4f} | "
        f"{r['uniform_coverage']:.4f} | {r['geo_worst']:.4f} | {r['uniform_worst']:.4f} | "
        f"{r['uniform_k_for_coverage']} | {r['uniform_k_for_worst']} |"
        for r in rows
    ]
    return head + "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.upstream_keyframes", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--root", default=str(Path(__file__).resolve().parents[1] / ".." / "shared" / "realdata" / "7scenes"))
    ap.add_argument("--thresholds", default="0.3,0.4,0.5,0.6", help="comma-separated similarity thresholds")
    ap.add_argument("--downsample", type=int, default=2, help="depth subsampling factor (intrinsics follow)")
    ap.add_argument("--delta", type=float, default=kf.DEFAULT_DELTA_M)
    ap.add_argument("--lam", type=float, default=kf.DEFAULT_LAMBDA)
    ap.add_argument("--tau", type=float, default=kf.DEFAULT_TAU)
    ap.add_argument("--n-points", type=int, default=kf.DEFAULT_N_POINTS)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default=None, help="write the rows as JSON here")
    args = ap.parse_args(argv)
    load_s, capture = _median_time(lambda: load_7scenes(args.root, downsample=args.downsample), args.repeats)
    print(f"capture {capture.name}: {len(capture)} frames of {capture.depths.shape[1]}x{capture.depths.shape[2]} "
          f"depth; reading it takes {load_s:.2f} s (median of {args.repeats})")
    rows = compare(capture, [float(x) for x in args.thresholds.split(",")], delta=args.delta, lam=args.lam,
                   tau=args.tau, n_points=args.n_points, repeats=args.repeats)
    print(to_markdown(rows))
    for r in rows:
        print(f"threshold {r['threshold']:.2f}: selection {r['select_s']:.3f} s = {r['select_over_matrix']:.3f} x the "
              f"full-matrix baseline ({r['matrix_s']:.3f} s), {r['select_s'] / load_s:.3f} x reading the capture")
    if args.out:
        meta = {"frames": len(capture), "depth_hw": list(capture.depths.shape[1:]), "load_s": load_s,
                "delta": args.delta, "lam": args.lam, "tau": args.tau, "n_points": args.n_points}
        Path(args.out).write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

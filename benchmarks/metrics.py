"""Time the metric functions at realistic sizes next to brute-force references measured in the same run.

    python benchmarks/metrics.py            # prints a Markdown table (medians over repeats)

References: ADD-SB by a dense pairwise-distance matrix (numpy), box IoU by scipy's
HalfspaceIntersection + ConvexHull (what one would write without the clipping code), GIoU likewise.
"""

from __future__ import annotations

import statistics
import time

import numpy as np
from scipy.optimize import linprog
from scipy.spatial import ConvexHull, HalfspaceIntersection, cKDTree
from scipy.spatial.transform import Rotation

from gizmo_gym import metrics as M
from gizmo_gym.pose import PoseState, box_corners


def timeit(fn, repeat=5):
    out = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return statistics.median(out)


def add_sb_brute(a, b):
    d2 = (a * a).sum(1)[:, None] + (b * b).sum(1)[None] - 2 * a @ b.T
    d = np.sqrt(np.maximum(d2, 0))
    return 0.5 * (d.min(1).mean() + d.min(0).mean())


def iou_ref(a, b):
    eq = np.vstack([ConvexHull(box_corners(a)).equations, ConvexHull(box_corners(b)).equations])
    A, off = eq[:, :3], eq[:, 3]
    res = linprog(np.r_[0, 0, 0, -1], A_ub=np.c_[A, np.linalg.norm(A, axis=1)], b_ub=-off, bounds=[(None, None)] * 3 + [(0, None)])
    if res.x is None or res.x[3] < 1e-10:
        inter = 0.0
    else:
        inter = ConvexHull(HalfspaceIntersection(eq, res.x[:3]).intersections).volume
    return inter / (np.prod(a.size) + np.prod(b.size) - inter)


def main():
    rng = np.random.default_rng(0)
    rows = []
    a = rng.normal(size=(10_000, 3))
    b = a + rng.normal(0, 0.01, a.shape)
    t_ours = timeit(lambda: M.add_sb(a, b))
    tree = cKDTree(b)
    t_tree = timeit(lambda: M.add_sb(a, b, tree_gt=tree))
    t_ref = timeit(lambda: add_sb_brute(a, b), repeat=3)
    err = abs(M.add_sb(a, b) - add_sb_brute(a, b))
    rows.append(("ADD-SB, 10k vs 10k points", t_ours, t_ref, err))
    rows.append(("ADD-SB, 10k vs 10k, GT tree prebuilt", t_tree, t_ref, err))

    def rb():
        return PoseState(center=rng.normal(0, 0.3, 3), rotation=Rotation.random(random_state=int(rng.integers(2**31))).as_matrix(), size=rng.uniform(0.2, 1.0, 3))

    pairs = [(rb(), rb()) for _ in range(1000)]
    t_ours = timeit(lambda: [M.box_iou_3d(x, y) for x, y in pairs], repeat=3)
    t_ref = timeit(lambda: [iou_ref(x, y) for x, y in pairs], repeat=1)
    err = max(abs(M.box_iou_3d(x, y) - iou_ref(x, y)) for x, y in pairs[:200])
    rows.append(("box IoU 3D, 1k oriented pairs", t_ours, t_ref, err))
    t_g = timeit(lambda: [M.box_giou_3d(x, y) for x, y in pairs], repeat=3)
    rows.append(("box GIoU 3D, 1k oriented pairs", t_g, float("nan"), float("nan")))
    pts = rng.normal(size=(20_000, 3))
    t_d = timeit(lambda: M.diameter(pts))
    brute_diam = lambda: np.sqrt(max(((pts[i : i + 500, None] - pts[None]) ** 2).sum(-1).max() for i in range(0, len(pts), 500)))  # noqa: E731
    t_dref = timeit(brute_diam, repeat=1)
    rows.append(("diameter, 20k points", t_d, t_dref, abs(M.diameter(pts) - brute_diam())))
    print("| metric | ours (ms) | brute-force reference (ms) | speed-up | max abs difference |")
    print("|---|---|---|---|---|")
    for name, t, r, e in rows:
        sp = f"{r / t:.1f}x" if r == r else "—"
        print(f"| {name} | {t * 1e3:.2f} | {r * 1e3:.1f} | {sp} | {e:.2e} |")


if __name__ == "__main__":
    main()

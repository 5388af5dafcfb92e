"""Benchmark of the GizmoAct observation renderer against a straightforward baseline, in one run.

Scene: a room of boxes (floor, two walls, a table) with a 20,480-triangle asset on the table, captured
by ``render_rgbd`` from four cameras; the scene cloud is the back-projection of those depth maps in
scan order (row by row, as a real capture delivers it), subsampled to 200,000 points.

Timed, interleaved call by call (the machine is noisy, so only medians of interleaved runs compare):
    * fast: one ``ObservationRenderer`` for the task (static geometry uploaded once, cloud sorted by
      Morton code, capture-camera cloud layers cached, CPU splat on llvmpipe, orthographic views
      resampled from per-axis canonical G-buffers, back-face culling for the closed asset),
      ``render_views`` per call.
    * baseline: the same images through the same GL code with every optimisation off: a new renderer per
      call (re-upload of the cloud and the asset), unsorted GL_POINTS, no cached layers, the asset
      rasterised in every view, no culling.

Observations: "default" = 1 main pair + orthographic x, y, z at 448 px; "4-view" = 4 main pairs +
orthographic x, y, z; "permute_axis" (fast only) = 1 main pair + six asset-only views. Every call gets
a new asset pose (rotation, translation and size all change), so neither the per-state tile cache nor
anything keyed on the size helps: these are worst-case step costs. "switch_obs" (fast only) is the
step after a ``switch_obs`` action: permute_axis mode for the state just rendered in default mode (the
main pair comes from the per-state cache).

Run: ``python benchmarks/render.py [--repeats 15] [--json out.json]``.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np

from gizmo_gym.pose import PoseState, euler_zxy_matrix
from gizmo_gym.render import Camera, MeshInstance, ObservationRenderer, render_rgbd, renderer_info


def box(lo, hi):
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    v = np.array([[hi[0] if i & 4 else lo[0], hi[1] if i & 2 else lo[1], hi[2] if i & 1 else lo[2]] for i in range(8)])
    f = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1], [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    return v, f


def asset_mesh(seed: int = 0):
    """A closed, asymmetric 20,480-triangle blob in the canonical unit box."""
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=5)
    v = m.vertices.copy()
    rng = np.random.default_rng(seed)
    w = rng.normal(size=(6, 3))
    v *= (1.0 + 0.25 * np.sin(v @ w.T).sum(1, keepdims=True) / 3.0) * np.array([1.0, 0.7, 1.3])
    v = (v - (v.max(0) + v.min(0)) / 2) / (v.max(0) - v.min(0))
    col = (np.clip(0.5 + 0.5 * v, 0, 1) * [180, 120, 90] + 60).astype(np.uint8)
    return v, m.faces.astype(np.int32), col


def build_scene(n_points: int = 200_000, width: int = 640, height: int = 480, seed: int = 0):
    rng = np.random.default_rng(seed)
    target = PoseState(center=[0.1, 0.05, 0.86], rotation=euler_zxy_matrix(30.0, 0.0, 0.0), size=[0.22, 0.16, 0.26])
    av, af, ac = asset_mesh(seed)
    parts = [
        (box([-2, -2, -0.02], [2, 2, 0.0]), (150, 130, 110)),
        (box([-2, 1.9, 0], [2, 2.0, 2.5]), (200, 200, 190)),
        (box([-2.0, -2, 0], [-1.9, 2, 2.5]), (170, 190, 200)),
        (box([-0.5, -0.4, 0.70], [0.6, 0.5, 0.73]), (120, 80, 50)),
        (box([-0.45, -0.35, 0.0], [-0.4, -0.3, 0.70]), (90, 60, 40)),
        (box([0.5, 0.4, 0.0], [0.55, 0.45, 0.70]), (90, 60, 40)),
        (box([-1.2, 1.0, 0.0], [-0.7, 1.6, 1.1]), (60, 90, 140)),
    ]
    meshes = [MeshInstance(v, f, color=c) for (v, f), c in parts]
    meshes.append(MeshInstance(target.center + (av * target.size) @ target.rotation.T, af, vertex_colors=ac))
    K = np.array([[525.0, 0, 319.5], [0, 525.0, 239.5], [0, 0, 1]])
    frames, clouds = [], []
    for k, eye in enumerate([[1.3, -1.4, 1.6], [-0.9, -1.5, 1.5], [1.6, 0.5, 1.4], [0.2, -1.7, 2.0]]):
        cam = Camera.look_at(eye, target.center, [0, 0, 1], K, width, height)
        rgb, depth, _ = render_rgbd(meshes, cam)
        noise = rng.integers(-6, 7, rgb.shape)
        rgb = np.clip(rgb.astype(int) + noise, 0, 255).astype(np.uint8)
        vv, uu = np.nonzero(depth > 0)  # row-major: scan order
        z = depth[vv, uu].astype(np.float64)
        pc = np.stack([(uu - K[0, 2]) * z / K[0, 0], (vv - K[1, 2]) * z / K[1, 1], z], 1)
        pw = pc @ cam.cam_to_world[:3, :3].T + cam.cam_to_world[:3, 3]
        clouds.append((pw, rgb[vv, uu]))
        frames.append((rgb, K, cam.cam_to_world))
    pts = np.vstack([c[0] for c in clouds])
    cols = np.vstack([c[1] for c in clouds])
    keep = np.linspace(0, len(pts) - 1, n_points).astype(np.int64)  # stride subsample, scan order kept
    return pts[keep], cols[keep], (av, af, ac), frames, target


def perturbed(target: PoseState, rng) -> PoseState:
    rot = target.rotation @ euler_zxy_matrix(*rng.uniform(-25, 25, 3))
    return PoseState(target.center + rng.uniform(-0.03, 0.03, 3), rot, target.size * rng.uniform(0.85, 1.15, 3))


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=15, help="timed calls per configuration (after 2 warm-ups)")
    ap.add_argument("--size", type=int, default=448, help="image side in pixels")
    ap.add_argument("--points", type=int, default=200_000, help="scene cloud size")
    ap.add_argument("--json", default=None, help="also write the results here")
    args = ap.parse_args(argv)

    pts, cols, (av, af, ac), frames, target = build_scene(args.points)
    fast = ObservationRenderer(pts, cols, av, af, ac, frames, args.size)
    radius = fast.point_radius  # the baseline splats the same point size
    print(f"renderer: {renderer_info()['GL_RENDERER']}; cloud {len(pts)} points, asset {len(af)} triangles, "
          f"{args.size}px, point radius {radius * 1000:.2f} mm, back-face culling {fast.cull_back_faces}")

    def baseline(state, main):
        r = ObservationRenderer(pts, cols, av, af, ac, frames, args.size, point_radius=radius, sort_points=False,
                                cloud_splat="gl", cache_static_layers=False, cull_back_faces=False)
        try:
            return r.render_views(state, main_frames=main)
        finally:
            r.release()

    configs = {
        "default": ([0], "default"),
        "4-view": ([0, 1, 2, 3], "default"),
    }
    rng = np.random.default_rng(1)
    times: dict[str, list[float]] = {f"{k} {w}": [] for k in configs for w in ("fast", "baseline")}
    times["permute_axis fast"] = []
    times["switch_obs fast"] = []  # permute_axis right after a default observation of the same state
    cpu = {k: [] for k in times}  # process CPU time (all threads, llvmpipe's included): independent of load
    load0 = os.getloadavg()[0]

    def timed(key, it, fn, *a, **kw):
        t0, c0 = time.perf_counter(), time.process_time()
        fn(*a, **kw)
        if it >= 2:
            times[key].append(time.perf_counter() - t0)
            cpu[key].append(time.process_time() - c0)

    for it in range(args.repeats + 2):
        for name, (main, mode) in configs.items():
            state = perturbed(target, rng)  # a new state per call: no tile of an earlier call can be reused
            timed(f"{name} fast", it, fast.render_views, state, mode=mode, main_frames=main)
            timed(f"{name} baseline", it, baseline, state, main)
        timed("permute_axis fast", it, fast.render_views, perturbed(target, rng), mode="permute_axis", main_frames=[0])
        state = perturbed(target, rng)
        fast.render_views(state, main_frames=[0])
        timed("switch_obs fast", it, fast.render_views, state, mode="permute_axis", main_frames=[0])

    load = (load0, os.getloadavg()[0])
    result = {"renderer": renderer_info()["GL_RENDERER"], "repeats": args.repeats, "size": args.size, "points": len(pts),
              "triangles": int(len(af)), "load_average": load, "cpus": os.cpu_count(),
              "median_ms": {k: 1000 * float(np.median(v)) for k, v in times.items()},
              "median_cpu_ms": {k: 1000 * float(np.median(v)) for k, v in cpu.items()}}
    med, mc = result["median_ms"], result["median_cpu_ms"]
    print(f"load average {load[0]:.1f} -> {load[1]:.1f} on {os.cpu_count()} CPUs; medians of {args.repeats} interleaved calls")
    print(f"{'observation':<14}{'fast ms':>10}{'baseline ms':>14}{'ratio':>8}{'obs/s fast':>12}{'fast cpu ms':>13}{'base cpu ms':>13}")
    for name in configs:
        f, b = med[f"{name} fast"], med[f"{name} baseline"]
        result[f"{name} ratio"] = b / f
        print(f"{name:<14}{f:>10.1f}{b:>14.1f}{b / f:>8.2f}{1000 / f:>12.1f}{mc[f'{name} fast']:>13.1f}{mc[f'{name} baseline']:>13.1f}")
    for name in ("permute_axis", "switch_obs"):
        pf = med[f"{name} fast"]
        print(f"{name:<14}{pf:>10.1f}{'-':>14}{'-':>8}{1000 / pf:>12.1f}{mc[f'{name} fast']:>13.1f}{'-':>13}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(result, fh, indent=2)
    fast.release()
    return result


if __name__ == "__main__":
    main()

"""Benchmark and figures of the task package.

    python benchmarks/tasks.py timing [--repeats 5]        # per-task cost against baselines of the same run
    python benchmarks/tasks.py generate --num 1000 --workers 2 --config configs/tasks/mixed.yaml
    python benchmarks/tasks.py figures --out docs/img/tasks  # example captures for docs/tasks.md

(or ``python -m benchmarks.tasks ...``).

``timing`` measures, interleaved in one process (the machine is noisy), a task whose scene is new, a task
of the cached scene, and two baselines: rendering one capture frame of a scene (``render_rgbd`` at the
config's resolution) and reading one saved task back (``load_task``). It prints the medians and the
ratios of the task costs to the baselines, which carry over between machines better than seconds do.
``generate`` runs the CLI into a temporary folder and reports wall time and disk use.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _first_frame(scene, cfg):
    """The meshes and camera of a generated scene's first capture frame, as the scene simulator renders it."""
    from gizmo_gym.render import Camera
    from gizmo_gym.tasks.simulate import CAMERA_FAR_M, CAMERA_NEAR_M, layout_meshes

    cam = Camera(scene.K, scene.poses[0], cfg.width, cfg.height, near=CAMERA_NEAR_M, far=CAMERA_FAR_M)
    return layout_meshes(scene.layout), cam


def timing(repeats: int) -> None:
    from gizmo_gym.render import render_rgbd
    from gizmo_gym.tasks import generate as g
    from gizmo_gym.tasks.format import load_task, save_task

    cfg = g.default_config()
    first = g.generate_task(cfg, 0)  # context, meshes
    scene = g.generate_scene(cfg, 0)
    lay = scene.layout
    meshes, cam = _first_frame(scene, cfg)
    fresh, cached, render, load = [], [], [], []

    def clock(fn, out):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)

    with tempfile.TemporaryDirectory() as d:
        path = save_task(first, Path(d) / f"{first.task_id}.task.npz")
        for r in range(1, repeats + 1):
            seed = r * cfg.targets_per_scene  # the first task of scene r: builds it
            clock(lambda: g.generate_task(cfg, seed), fresh)
            clock(lambda: g.generate_task(cfg, seed + 1), cached)
            clock(lambda: render_rgbd(meshes, cam, light_dir=lay.light_dir, ambient=lay.ambient), render)
            clock(lambda: load_task(path), load)
    m = {k: statistics.median(v) for k, v in (("fresh", fresh), ("cached", cached), ("render", render), ("load", load))}
    per_task = (m["fresh"] + (cfg.targets_per_scene - 1) * m["cached"]) / cfg.targets_per_scene
    print(f"default_config ({cfg.num_frames} frames of {cfg.width}x{cfg.height}, {cfg.targets_per_scene} targets per "
          f"scene), medians of {repeats}:")
    print(f"  baselines: render one frame {m['render']:.4f} s, load_task {m['load']:.4f} s")
    print(f"  task with a new scene   {m['fresh']:.3f} s = {m['fresh'] / m['render']:.1f} x render, "
          f"{m['fresh'] / m['load']:.1f} x load")
    print(f"  task of a cached scene  {m['cached']:.4f} s = {m['cached'] / m['render']:.2f} x render, "
          f"{m['cached'] / m['load']:.2f} x load ({m['cached'] / m['fresh']:.3f} x a new scene)")
    print(f"  amortised               {per_task:.3f} s/task = {per_task / m['render']:.1f} x render, "
          f"{per_task / m['load']:.1f} x load")


def generate(num: int, workers: int, config: str) -> None:
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "gizmo_gym.tasks", "generate", "--config", config, "--num", str(num),
                        "--out", d, "--workers", str(workers), "--no-progress"], check=True, cwd=ROOT)
        dt = time.perf_counter() - t0
        size = sum(p.stat().st_size for p in Path(d).glob("*.task.npz"))
    print(f"{num} tasks of {config} on {workers} worker(s): {dt:.1f} s wall ({dt / num:.3f} s/task), {size / 1e9:.2f} GB")


def _overlay(frame, color=(0, 255, 0)) -> np.ndarray:
    rgb = frame.rgb.astype(np.float64).copy()
    if frame.mask is not None:
        rgb[frame.mask] = 0.55 * rgb[frame.mask] + 0.45 * np.array(color)
    out = rgb.astype(np.uint8)
    if frame.box2d is not None:
        x1, y1, x2, y2 = np.clip(np.round(frame.box2d).astype(int), 0, [frame.width - 1, frame.height - 1] * 2)
        for y in (y1, y2):
            out[y, x1 : x2 + 1] = (255, 255, 0)
        for x in (x1, x2):
            out[y1 : y2 + 1, x] = (255, 255, 0)
    return out


def _depth_vis(depth, lo=None, hi=None) -> np.ndarray:
    valid = depth > 0
    lo = lo if lo is not None else float(np.percentile(depth[valid], 2))
    hi = hi if hi is not None else float(np.percentile(depth[valid], 98))
    t = np.clip((depth - lo) / max(hi - lo, 1e-6), 0, 1)
    rgb = np.stack([255 * t, 255 * (1 - np.abs(2 * t - 1)), 255 * (1 - t)], -1).astype(np.uint8)
    rgb[~valid] = 0
    return rgb


def figures(out: Path) -> None:
    from PIL import Image

    from gizmo_gym.render import render_rgbd
    from gizmo_gym.tasks import generate as g
    from gizmo_gym.tasks.capture import DepthNoise, apply_depth_noise
    from gizmo_gym.tasks.real import default_ycbv_root, load_ycbv_tasks

    out.mkdir(parents=True, exist_ok=True)
    cfg = g.default_config()
    for fam, seed in (("room", 0), ("clutter", 8)):
        t = g.generate_task(cfg, seed)
        rows = [np.concatenate([_overlay(f), _depth_vis(f.depth)], 1) for f in t.frames[:2]]
        Image.fromarray(np.concatenate(rows, 0)).save(out / f"synthetic_{fam}.png")
        print(f"{fam}: {t.task_id} '{t.referring_text}' mismatch={t.mismatch}")
    # noise model: exact vs noisy depth of one frame
    scene = g.generate_scene(cfg, 0)
    lay = scene.layout
    meshes, cam = _first_frame(scene, cfg)
    _, exact, _ = render_rgbd(meshes, cam, light_dir=lay.light_dir, ambient=lay.ambient)
    noisy = apply_depth_noise(exact, scene.K, np.random.default_rng(0), DepthNoise())
    v = exact > 0
    lo, hi = float(np.percentile(exact[v], 2)), float(np.percentile(exact[v], 98))
    err = np.zeros(exact.shape + (3,), np.uint8)
    both = (noisy > 0) & v
    e = np.clip(np.abs(noisy - exact) / 0.01, 0, 1)
    err[both] = (np.stack([255 * e, 255 * e, 255 * e], -1)[both]).astype(np.uint8)
    err[v & (noisy == 0)] = (255, 0, 255)
    Image.fromarray(np.concatenate([_depth_vis(exact, lo, hi), _depth_vis(noisy, lo, hi), err], 1)).save(out / "depth_noise.png")
    if (default_ycbv_root() / "data").is_dir():
        tasks = load_ycbv_tasks()
        t = tasks[0]
        from gizmo_gym.tasks.capture import project_points

        img = _overlay(t.frames[0], color=(0, 120, 255))
        for tt in tasks[:3]:
            uv, _ = project_points(tt.object_points.astype(np.float64), tt.frames[0].K, tt.frames[0].cam_to_world)
            px = np.rint(uv).astype(int)
            ok = (px[:, 0] >= 0) & (px[:, 0] < 640) & (px[:, 1] >= 0) & (px[:, 1] < 480)
            img[px[ok, 1], px[ok, 0]] = (0, 255, 255)
        Image.fromarray(np.concatenate([img, _depth_vis(t.frames[0].depth)], 1)).resize((640, 240)).save(out / "ycbv_real.png")
        print(f"ycbv: {len(tasks)} tasks")


def main() -> None:
    p = argparse.ArgumentParser()
    sub = p.add_subparsers(dest="cmd", required=True)
    t = sub.add_parser("timing")
    t.add_argument("--repeats", type=int, default=5)
    g = sub.add_parser("generate")
    g.add_argument("--num", type=int, default=1000)
    g.add_argument("--workers", type=int, default=2)
    g.add_argument("--config", default=str(ROOT / "configs" / "tasks" / "mixed.yaml"))
    f = sub.add_parser("figures")
    f.add_argument("--out", default=str(ROOT / "docs" / "img" / "tasks"))
    a = p.parse_args()
    if a.cmd == "timing":
        timing(a.repeats)
    elif a.cmd == "generate":
        generate(a.num, a.workers, a.config)
    else:
        figures(Path(a.out))


if __name__ == "__main__":
    main()

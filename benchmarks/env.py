"""Env throughput: steps/s of GizmoPlacement-v0 in one process and with 2 async vector-env processes.

    python benchmarks/env.py [--seconds 20] [--image-size 448]

Two regimes, both measured in this run:
- "task pool": 8 tasks generated once and passed to the env(s); resets reuse them, so the figure is
  the step cost (render + metrics + parse).
- "default": `gym.make("GizmoPlacement-v0")` as is, a fresh synthetic task generated at every reset.
Each episode is 11 `update_pose` turns and a `stop` (12 steps). OPENBLAS_NUM_THREADS=1 in every process.
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402

import gizmo_gym  # noqa: E402,F401

ACTIONS = ['<update_pose>{"rotate":{"z":1.5,"x":-0.5},"translate":{"x":0.01}}</update_pose>'] * 11 + ["<stop>{}</stop>"]


def run_single(kwargs: dict, seconds: float) -> float:
    env = gym.make("GizmoPlacement-v0", **kwargs)
    env.reset(seed=0)
    n, t0, t = 0, time.perf_counter(), 0
    while time.perf_counter() - t0 < seconds:
        _, _, term, trunc, _ = env.step(ACTIONS[t])
        n += 1
        t += 1
        if term or trunc:
            env.reset()
            t = 0
    rate = n / (time.perf_counter() - t0)
    env.close()
    return rate


def run_vector(kwargs: dict, seconds: float, num_envs: int = 2) -> float:
    # spawn: this process already rendered (run_single), and Mesa cannot start a context in a forked child
    envs = gym.make_vec("GizmoPlacement-v0", num_envs=num_envs, vectorization_mode="async", vector_kwargs={"context": "spawn"}, **kwargs)
    envs.reset(seed=0)
    n, t0, t = 0, time.perf_counter(), np.zeros(num_envs, int)
    while time.perf_counter() - t0 < seconds:
        _, _, term, trunc, _ = envs.step(tuple(ACTIONS[i] for i in t))
        n += num_envs
        t = np.where(term | trunc, 0, t + 1)  # next-step autoreset: the step after a done is a reset
    rate = n / (time.perf_counter() - t0)
    envs.close()
    return rate


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--image-size", type=int, default=448)
    a = ap.parse_args()
    from gizmo_gym.tasks import default_config, generate_task

    pool = [generate_task(default_config(), s) for s in range(8)]
    rows = []
    for name, kw in (("task pool", {"tasks": pool}), ("default (new task every reset)", {})):
        kw = dict(kw, image_size=a.image_size)
        one = run_single(kw, a.seconds)
        two = run_vector(kw, a.seconds)
        rows.append((name, one, two))
    print(f"GizmoPlacement-v0, {a.image_size} px, 1 main view + 3 orthographic views, {os.cpu_count()} CPUs, load {os.getloadavg()[0]:.1f}")
    print("| regime | 1 process (steps/s) | 2 async processes (steps/s) | scaling |")
    print("|---|---|---|---|")
    for name, one, two in rows:
        print(f"| {name} | {one:.1f} | {two:.1f} | {two / one:.2f}x |")


if __name__ == "__main__":
    main()

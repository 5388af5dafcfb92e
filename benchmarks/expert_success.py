"""Success of the privileged expert (clean and with DART injection) over generated tasks, per initializer.

    python benchmarks/expert_success.py [--num 500] [--config configs/tasks/default.yaml]

Tasks come from the task generator (scenes shared by consecutive seeds); each initializer re-draws x0
for the same targets. Episodes run on the pose with `gizmo_gym.actions.apply_action`, the function the
env's `step` applies (no rendering: the expert never looks at images). Success = the expert stops by
itself within 12 turns with ADD-SB < 0.05 · diameter and rotation error < 1° (symmetry-aware), measured
by `gizmo_gym.scoring.TaskScorer` (what the env reports in `info["metrics"]`).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from expert.inject import InjectingExpert, InjectionConfig
from gizmo_gym.actions import apply_action, parse_action
from gizmo_gym.tasks import INITIALIZERS, TaskGenConfig, default_config, generate_task, initial_pose_for_task


def run(task, x0, inject: bool, seed: int, max_turns: int = 12):
    pol = InjectingExpert(seed=seed, config=InjectionConfig(prob=0.35 if inject else 0.0))
    x, stopped, n_inj = x0, False, 0
    for t in range(max_turns):
        text, injected, _ = pol.act(x, task.target, max_turns - t, task.symmetry)
        n_inj += injected
        a = parse_action(text)
        if a.name == "stop":
            stopped = True
            break
        x = apply_action(x, a)
    return x, stopped, t + 1, n_inj


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--num", type=int, default=500)
    ap.add_argument("--config", default=None)
    a = ap.parse_args()
    cfg = TaskGenConfig.from_yaml(a.config) if a.config else default_config()
    from gizmo_gym.scoring import TaskScorer

    t0 = time.perf_counter()
    tasks = [generate_task(cfg, s) for s in range(a.num)]
    t_gen = time.perf_counter() - t0
    scorers = [TaskScorer(t) for t in tasks]  # the env's own metric code
    print(f"{a.num} tasks generated in {t_gen:.0f} s; {sum(bool(t.symmetry) for t in tasks)} symmetric")
    print("| initializer | injection | success | stopped by itself | mean turns | max turns | injected turns / episode |")
    print("|---|---|---|---|---|---|---|")
    for init in INITIALIZERS:
        for inject in (False, True):
            ok = stop = 0
            turns, injs = [], []
            for i, task in enumerate(tasks):
                x0 = initial_pose_for_task(task, init, np.random.default_rng([i, 7]))
                x, stopped, n, n_inj = run(task, x0, inject, seed=i)
                m = scorers[i].evaluate(x)
                ok += stopped and m["add_sb_rel"] < 0.05 and m["rotation_error_deg"] < 1.0
                stop += stopped
                turns.append(n)
                injs.append(n_inj)
            n = len(tasks)
            print(f"| {init} | {'on' if inject else 'off'} | {ok / n:.1%} | {stop / n:.1%} | {np.mean(turns):.2f} | {max(turns)} | {np.mean(injs):.2f} |", flush=True)
    print(f"total {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()

"""Run one episode of ``GizmoPlacement-v0`` (embedded default tasks) with the privileged expert and write its frames.

    python -m expert --out out/episode [--seed 0] [--initializer boxer] [--inject] [--image-size 448]

Writes ``OUT/turn_XX.png`` (the labelled composite of every image the policy saw that turn),
``OUT/episode.json`` (prompts, actions, rewards, per-turn metrics) and ``OUT/index.html``.
"""

from __future__ import annotations

import argparse
import html
import json
import sys
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m expert", description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="out/episode")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--initializer", default=None, choices=["random", "boxer", "any6d", "sam3d"],
                    help="initial-pose distribution (default: the task's own x0)")
    ap.add_argument("--inject", action="store_true", help="DART error injection on")
    ap.add_argument("--image-size", type=int, default=448)
    a = ap.parse_args(argv)

    from PIL import Image

    from expert.inject import InjectingExpert, InjectionConfig
    from gizmo_gym.env_config import EnvConfig, make_env
    from gizmo_gym.errors import ConfigError

    try:
        cfg = EnvConfig(initializer=a.initializer, image_size=a.image_size).validate()
    except ConfigError as e:
        ap.error(str(e))
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    env = make_env(cfg, render_mode="rgb_array")
    obs, info = env.reset(seed=a.seed)
    task = env.unwrapped.task
    policy = InjectingExpert(seed=a.seed, config=InjectionConfig(prob=0.5 if a.inject else 0.0))
    turns = []
    done, t = False, 0
    while True:
        Image.fromarray(env.render()).save(out / f"turn_{t:02d}.png")
        rec = {"turn": t, "prompt": obs["prompt"], "metrics": info["metrics"], "levels": info["levels"]}
        if done:
            turns.append(rec)
            break
        text, injected, _ = policy.act(env.unwrapped.state, task.target, info["turns_left"], task.symmetry)
        obs, reward, term, trunc, info = env.step(text)
        rec.update(action=text, injected=injected, reward=reward)
        turns.append(rec)
        done = term or trunc
        t += 1
    env.close()
    summary = {"task_id": task.task_id, "category": task.category, "initializer": task.initializer, "mismatch": task.mismatch,
               "final_reward": reward, "turns": turns}
    (out / "episode.json").write_text(json.dumps(summary, indent=2))
    rows = []
    for r in turns:
        m = ", ".join(f"{k}={v:.4g}" for k, v in r["metrics"].items())
        act = html.escape(r.get("action", "(episode over)")) + (" <b>(injected error)</b>" if r.get("injected") else "")
        rows.append(f"<h3>turn {r['turn']}</h3><img src='turn_{r['turn']:02d}.png' style='max-width:100%'><p><code>{act}</code><br><small>{html.escape(m)}</small></p>")
    (out / "index.html").write_text(f"<!doctype html><meta charset='utf-8'><title>{task.task_id}</title><h1>{html.escape(task.task_id)}: {html.escape(task.category)} "
                                    f"(initializer {task.initializer}), reward {reward:.3f}</h1>" + "\n".join(rows))
    print(f"{len(turns) - 1} turns, final reward {reward:.3f}, rotation error {turns[-1]['metrics']['rotation_error_deg']:.3f} deg, "
          f"GIoU {turns[-1]['metrics']['giou_3d']:.4f}; frames in {out}/ (open {out}/index.html)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

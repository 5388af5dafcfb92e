"""Regenerate the pictures of docs/env.md: ``python benchmarks/figures_env.py`` (writes docs/img/env/*.png).

``--out DIR`` writes them elsewhere. Also runs as ``python -m benchmarks.figures_env`` from the repository root.
"""

import argparse
from pathlib import Path

import gymnasium as gym
from PIL import Image

import gizmo_gym  # noqa: F401

OUT = Path(__file__).resolve().parents[1] / "docs" / "img" / "env"


def save(env, out: Path, name: str) -> None:
    img = Image.fromarray(env.render())
    img.thumbnail((1600, 1600))
    img.save(out / f"{name}.png", optimize=True)


def main(argv=None) -> list[Path]:
    ap = argparse.ArgumentParser(description="Write the example env renders of docs/env.md")
    ap.add_argument("--out", type=Path, default=OUT, help="output folder (default: docs/img/env)")
    out = ap.parse_args(argv).out
    out.mkdir(parents=True, exist_ok=True)
    env = gym.make("GizmoPlacement-v0", render_mode="rgb_array", image_size=320, initializer="boxer")
    env.reset(seed=2)
    save(env, out, "default_mode")
    env.step("<switch_obs>permute_axis</switch_obs>")
    save(env, out, "permute_axis_mode")
    env.close()
    env = gym.make("GizmoPlacement-v0", render_mode="rgb_array", image_size=320, num_views=2, aux_views=2, initializer="sam3d")
    env.reset(seed=2)
    save(env, out, "two_main_two_aux")
    env.close()
    written = sorted(out.glob("*.png"))
    print(f"wrote {[p.name for p in written]} to {out}")
    return written


if __name__ == "__main__":
    main()

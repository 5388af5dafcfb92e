"""Regenerate the pictures of docs/env.md:  python docs/env_figures.py  (writes docs/img/env/*.png)."""

from pathlib import Path

import gymnasium as gym
from PIL import Image

import gizmo_gym  # noqa: F401

OUT = Path(__file__).resolve().parent / "img" / "env"


def save(env, name):
    img = Image.fromarray(env.render())
    img.thumbnail((1600, 1600))
    img.save(OUT / f"{name}.png", optimize=True)


def main():
    OUT.mkdir(parents=True, exist_ok=True)
    env = gym.make("GizmoPlacement-v0", render_mode="rgb_array", image_size=320, initializer="boxer")
    env.reset(seed=2)
    save(env, "default_mode")
    env.step("<switch_obs>permute_axis</switch_obs>")
    save(env, "permute_axis_mode")
    env.close()
    env = gym.make("GizmoPlacement-v0", render_mode="rgb_array", image_size=320, num_views=2, aux_views=2, initializer="sam3d")
    env.reset(seed=2)
    save(env, "two_main_two_aux")
    env.close()
    print(f"wrote {sorted(p.name for p in OUT.glob('*.png'))}")


if __name__ == "__main__":
    main()

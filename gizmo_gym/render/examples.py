"""Example observations for the docs: ``python -m gizmo_gym.render.examples --out docs/img/observation``.

Renders every view mode from two real tasks built by :mod:`gizmo_gym.tasks` — synthetic task 0 of the
default generation config, and the first task of the real YCB-Video frames in ``../shared/realdata/ycbv``
(skipped with a message when that folder is absent) — at the task's initial pose and at its target pose.
Each PNG is one observation: its images side by side (two rows for the ``permute_axis`` mode).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from gizmo_gym.render.observation import ObservationRenderer

__all__ = ["renderer_for_task", "save_observation", "main"]


def renderer_for_task(task, image_size: int = 448, **kw) -> ObservationRenderer:
    """An :class:`ObservationRenderer` for a :class:`gizmo_gym.tasks.Task` (all of its frames)."""
    frames = [(f.rgb, f.K, f.cam_to_world) for f in task.frames]
    return ObservationRenderer(task.scene_points, task.scene_colors, task.asset_vertices, task.asset_faces, task.asset_colors, frames, image_size, **kw)


def save_observation(views, path: Path, per_row: int = 4) -> Path:
    """Tile ``[(caption, image), ...]`` into rows of ``per_row`` images and write a PNG."""
    from PIL import Image

    imgs = [im for _, im in views]
    s = imgs[0].shape[0]
    rows = [imgs[i : i + per_row] for i in range(0, len(imgs), per_row)]
    grid = np.zeros((s * len(rows), s * min(per_row, len(imgs)), 3), np.uint8)
    for r, row in enumerate(rows):
        for c, im in enumerate(row):
            grid[r * s : (r + 1) * s, c * s : (c + 1) * s] = im
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(grid).save(path, optimize=True)
    return path


def render_task_examples(task, name: str, out: Path, image_size: int) -> list[Path]:
    r = renderer_for_task(task, image_size)
    n = len(task.frames)
    written = []
    for pose_name, state in (("initial", task.initial), ("target", task.target)):
        written.append(save_observation(r.render_views(state, main_frames=[0]), out / f"{name}_default_{pose_name}.png"))
    main = list(range(min(n, 2)))
    aux = list(range(len(main), min(n, 4)))
    if n > 1:
        views = r.render_views(task.initial, main_frames=main, aux_frames=aux, ortho_axes=())
        written.append(save_observation(views, out / f"{name}_multiview_initial.png"))
    written.append(save_observation(r.render_views(task.initial, mode="permute_axis", main_frames=[0]), out / f"{name}_permute_axis_initial.png"))
    r.release()
    return written


def main(argv=None) -> list[Path]:
    ap = argparse.ArgumentParser(description="Write example observation PNGs for docs/observation.md")
    ap.add_argument("--out", default="docs/img/observation", help="output folder")
    ap.add_argument("--size", type=int, default=448, help="image side (px)")
    args = ap.parse_args(argv)
    out = Path(args.out)
    from gizmo_gym.tasks import default_config, generate_task, load_ycbv_tasks

    written = render_task_examples(generate_task(default_config(), 0), "synthetic", out, args.size)
    try:
        tasks = load_ycbv_tasks()
    except Exception as exc:  # the real data lives outside the repository
        print(f"skipping YCB-Video examples: {exc}")
    else:
        written += render_task_examples(tasks[0], "ycbv", out, args.size)
    for p in written:
        print(p)
    return written


if __name__ == "__main__":
    main()

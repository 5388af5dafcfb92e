"""Example observations for docs/observation.md: ``python benchmarks/figures_observation.py --out docs/img/observation``.

Renders every view mode from two real tasks built by :mod:`gizmo_gym.tasks` — synthetic task 0 of the
default generation config, and the first task of the real YCB-Video frames in ``../shared/realdata/ycbv``
(skipped with a message when that folder is absent) — at the task's initial pose and at its target pose.
Each PNG is one observation: its images side by side (two rows for the ``permute_axis`` mode).

``python benchmarks/figures_observation.py --cue-stats`` instead prints, for synthetic tasks 0-2 and the first
YCB-Video task, the share of asset pixels that show the occlusion cue at the TARGET pose, with the
default tolerance and with the former fixed 1 cm (the table in ``docs/observation.md``).

Also runs as ``python -m benchmarks.figures_observation`` from the repository root.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from gizmo_gym.render import ObservationRenderer, tile_images
from gizmo_gym.tasks import default_config, generate_task, load_ycbv_tasks

__all__ = ["renderer_for_task", "save_observation", "cue_statistics", "main"]

#: The occlusion rule before the object-scaled tolerance: a fixed 1 cm along the view ray.
OLD_CUE_RULE = dict(occlusion_tolerance=0.01, occlusion_rel_tolerance=0.0, occlusion_spacing_tolerance=0.0, occlusion_slope_cap=0.0)


def renderer_for_task(task, image_size: int = 448, **kw) -> ObservationRenderer:
    """An :class:`ObservationRenderer` for a :class:`gizmo_gym.tasks.Task` (all of its frames)."""
    frames = [(f.rgb, f.K, f.cam_to_world) for f in task.frames]
    return ObservationRenderer(task.scene_points, task.scene_colors, task.asset_vertices, task.asset_faces, task.asset_colors, frames, image_size, **kw)


def save_observation(views, path: Path, per_row: int = 4) -> Path:
    """Tile ``[(caption, image), ...]`` into rows of ``per_row`` images and write a PNG."""
    from PIL import Image

    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(tile_images([im for _, im in views], per_row=per_row)).save(path, optimize=True)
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


def cue_statistics(task, image_size: int = 448, **renderer_kw) -> list[tuple[str, int, int]]:
    """``(view caption, cue pixels, asset pixels)`` of the default observation at the task's target pose.

    Cue pixels are found exactly by rendering the cue opaque in a colour nothing else uses; asset pixels
    by rendering the same views with no cloud.
    """
    mark = (255, 0, 255)
    frames = [(f.rgb, f.K, f.cam_to_world) for f in task.frames[:1]]
    mesh = (task.asset_vertices, task.asset_faces, task.asset_colors, frames, image_size)
    r = ObservationRenderer(task.scene_points, task.scene_colors, *mesh, occlusion_color=mark, occlusion_alpha=1.0, **renderer_kw)
    bare = ObservationRenderer(np.zeros((0, 3)), np.zeros((0, 3), np.uint8), *mesh, background=(1, 2, 3))
    out = []
    for (cap, img), (_, ref) in zip(r.render_views(task.target)[1:], bare.render_views(task.target)[1:]):
        asset = ~(ref == (1, 2, 3)).all(-1)
        out.append((cap.split(" |")[0], int((img == mark).all(-1).sum()), int(asset.sum())))
    r.release()
    bare.release()
    return out


def _print_cue_stats(tasks) -> None:
    for name, task in tasks:
        for rule, kw in (("old 1 cm", OLD_CUE_RULE), ("default", {})):
            stats = cue_statistics(task, **kw)
            print(f"{name:40s} {rule:9s} " + "  ".join(f"{c}: {100.0 * g / max(a, 1):.1f}%" for c, g, a in stats))


def main(argv=None) -> list[Path]:
    ap = argparse.ArgumentParser(description="Write example observation PNGs for docs/observation.md")
    ap.add_argument("--out", default="docs/img/observation", help="output folder")
    ap.add_argument("--size", type=int, default=448, help="image side (px)")
    ap.add_argument("--cue-stats", action="store_true", help="print occlusion-cue shares at the target pose instead")
    args = ap.parse_args(argv)
    out = Path(args.out)
    if args.cue_stats:
        tasks = [(f"synthetic {i} ({generate_task(default_config(), i).category})", generate_task(default_config(), i)) for i in range(3)]
        try:
            y = load_ycbv_tasks()[0]
            tasks.append((y.task_id, y))
        except Exception as exc:  # the real data lives outside the repository
            print(f"skipping YCB-Video: {exc}")
        _print_cue_stats(tasks)
        return []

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

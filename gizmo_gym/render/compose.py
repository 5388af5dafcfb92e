"""Tile planning and compositing of one observation (:class:`~gizmo_gym.render.observation.ObservationRenderer`).

Every rendered image of an observation is a :class:`Tile`: caption, camera, point-cloud layer, gizmo
length and what of the overlay it draws (asset, gizmo). :func:`plan_tiles` lists the tiles of one call in output order and :func:`pending` keeps those
still to draw (each caption once, none already drawn for this state). The GL pass
(:mod:`~gizmo_gym.render.gl_passes`) draws them side by side into one strip; :func:`finish_tile` turns
a tile of the strip into its image — the CPU composite of an orthographic view
(:func:`~gizmo_gym.render.canonical.composite_view`) or the GL image in image row order — with the
gizmo letters and the caption (each when drawn); :func:`assemble` returns the finished images in ``render_views`` order.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gizmo_gym.render.canonical import ORTHO_UP, CanonicalView, composite_view, ortho_frame
from gizmo_gym.render.overlay import draw_caption, draw_labels
from gizmo_gym.render.rgbd import DEFAULT_AMBIENT, DEFAULT_LIGHT_CAM
from gizmo_gym.render.splat import crop_indices

__all__ = ["Tile", "plan_tiles", "pending", "ortho_caption", "ortho_crop", "finish_tile", "assemble",
           "GIZMO_LENGTH", "ORTHO_GIZMO_MAX"]

#: Gizmo arrow length as a fraction of the box's largest side: the tips reach beyond the box faces
#: (at most half a side from the centre), so each arrow and its letter read outside the box.
GIZMO_LENGTH = 0.75
#: In an orthographic view the arrows are at most this fraction of the view's half width, so the tips
#: and their letters stay inside the frame whatever the box's aspect ratio.
ORTHO_GIZMO_MAX = 0.85


@dataclass
class Tile:
    """One rendered image of an observation.

    Attributes:
        caption: the image's caption (also its key in the per-state cache).
        camera: its :class:`~gizmo_gym.render.camera.Camera` or ``OrthoCamera``.
        layer: ``("frame", k)`` (the cached cloud layer of capture camera ``k``), ``("ortho", axis)``
            (the cropped cloud from the view's camera) or None (the asset alone).
        gizmo_len: gizmo arrow length (m).
        axis: signed axis of an orthographic view, else None.
        composite: GL draws only the box and gizmo; the CPU composites asset and cloud (canonical.py).
        occlusion: ``(tol, cap)`` of the occlusion cue in this view, set before drawing.
        draw_asset: the asset (and so the occlusion cue) is drawn; else only the cloud, box and gizmo.
        draw_gizmo: the gizmo arrows and letters are drawn (the box always is).
    """

    caption: str
    camera: object
    layer: tuple | None
    gizmo_len: float
    axis: str | None = None
    composite: bool = False
    occlusion: tuple[float, float] | None = None
    draw_asset: bool = True
    draw_gizmo: bool = True


def ortho_caption(axis: str, prefix: str) -> str:
    """``"<prefix> <axis> | right <r>, up <u>"``: the caption naming the view's image axes."""
    right_vec = ortho_frame(axis)[2]
    ri = int(np.argmax(np.abs(right_vec)))
    right = ("+" if right_vec[ri] > 0 else "-") + "xyz"[ri]
    return f"{prefix} {axis} | right {right}, up +{ORTHO_UP[axis]}"


def plan_tiles(state, main, aux, ortho, *, asset_only: bool, composite: bool, draw_asset: bool = True,
               draw_gizmo: bool = True) -> list[Tile]:
    """The rendered tiles of one observation, in output order: main, aux, orthographic.

    Args:
        state: the asset's :class:`~gizmo_gym.pose.PoseState`.
        main: ``(k, camera)`` of each main view.
        aux: ``(k, camera)`` of each auxiliary view.
        ortho: ``(signed axis, OrthoCamera)`` of each orthographic view.
        asset_only: ``permute_axis`` mode: the orthographic views show the asset alone (``"asset ..."``).
        composite: orthographic views are composited on the CPU (the ``"cpu"`` splat).
        draw_asset: the overlay tiles (main, aux, ``"ortho ..."``) draw the asset; asset-only tiles always do.
        draw_gizmo: the overlay tiles draw the gizmo; asset-only tiles always do.
    """
    glen = GIZMO_LENGTH * float(state.size.max())
    opts = dict(draw_asset=bool(draw_asset), draw_gizmo=bool(draw_gizmo))
    tiles = [Tile(f"main {k}: render", cam, ("frame", k), glen, **opts) for k, cam in main]
    tiles += [Tile(f"aux {k}: render", cam, ("frame", k), glen, **opts) for k, cam in aux]
    for a, cam in ortho:
        caption = ortho_caption(a, "asset" if asset_only else "ortho")
        layer = None if asset_only else ("ortho", a)
        tiles.append(Tile(caption, cam, layer, min(glen, ORTHO_GIZMO_MAX * cam.half_width), axis=a, composite=composite,
                          **({} if asset_only else opts)))
    return tiles


def pending(tiles: list[Tile], done) -> list[Tile]:
    """The tiles still to draw: each caption once, none that ``done`` (caption -> image) already has."""
    seen, todo = set(), []
    for t in tiles:
        if t.caption not in done and t.caption not in seen:
            seen.add(t.caption)
            todo.append(t)
    return todo


def ortho_crop(points: np.ndarray, state, crop_margin: float) -> np.ndarray:
    """Indices of the cloud points in the box grown by ``crop_margin * max(size)`` on every side."""
    pad = crop_margin * float(state.size.max())
    w2l = np.hstack([state.rotation.T, (-state.rotation.T @ state.center)[:, None]])
    return crop_indices(points, w2l, 0.5 * state.size + pad)


def finish_tile(tile: Tile, strip: np.ndarray, column: int, labels, state, *, canonical=None, cloud=None,
                background=None, occ_color=None, occ_alpha=None, caption: bool = True) -> np.ndarray:
    """The finished image of ``tile``, drawn at ``column`` of the GL ``strip`` (bottom-up rows).

    A ``composite`` tile is the CPU composite of its ``canonical`` view (for a tile that does not draw the
    asset, an empty one: :meth:`~gizmo_gym.render.canonical.CanonicalView.empty`), its ``cloud`` splat and
    the strip's overlay pixels (``background`` (3,) uint8, ``occ_color`` (3,) 0..255 and ``occ_alpha`` of
    the cue); any other tile is the strip's pixels. Then the gizmo letters (``labels``) and, if
    ``caption``, the caption.
    """
    if tile.composite:
        view = canonical if tile.draw_asset else CanonicalView.empty(tile.axis)
        img = composite_view(
            view, state, tile.camera, strip, overlay_column=column, cloud=cloud,
            light_cam=DEFAULT_LIGHT_CAM, ambient=DEFAULT_AMBIENT, background=background,
            occ_color=occ_color, occ_alpha=occ_alpha, occ_tol=tile.occlusion[0], occ_cap=tile.occlusion[1],
        )
    else:
        img = np.ascontiguousarray(strip[:, column : column + tile.camera.width][::-1, :, :3])
    draw_labels(img, labels)
    if caption:
        draw_caption(img, tile.caption)
    return img


def assemble(main, tiles: list[Tile], inputs, done) -> list[tuple[str, np.ndarray]]:
    """``[(caption, image)]``: each main frame's input then its render, then the other tiles, as copies.

    Args:
        main: the main frame indices (``tiles`` starts with their renders).
        tiles: the call's tiles (:func:`plan_tiles`).
        inputs: frame index -> captioned input image.
        done: caption -> finished image.
    """
    out = []
    for k in main:
        out.append((f"main {k}: input", inputs[k].copy()))
        out.append((f"main {k}: render", done[f"main {k}: render"].copy()))
    out.extend((t.caption, done[t.caption].copy()) for t in tiles[len(main):])
    return out

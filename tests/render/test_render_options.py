"""``ObservationRenderer``'s drawing options ``draw_asset``, ``draw_gizmo`` and ``draw_captions``, on both the
CPU-composite (``cloud_splat="cpu"``) and the GL (``"gl"``) paths."""

import numpy as np
import pytest

from gizmo_gym.pose import PoseState, euler_zxy_matrix
from gizmo_gym.render import Camera, ObservationRenderer
from gizmo_gym.render.overlay import AXIS_COLORS, BOX_COLOR, _text_patch

S = 128
BG = (20, 20, 20)
WALL = (128, 128, 128)
PATCH = (200, 60, 200)
K = np.array([[300.0, 0.0, 159.5], [0.0, 300.0, 119.5], [0.0, 0.0, 1.0]])  # a 320x240 capture
STATE = PoseState(center=[0.05, 0.0, 1.0], rotation=euler_zxy_matrix(25.0, 15.0, -10.0), size=[0.5, 0.35, 0.6])
AXES = ("x", "-y", "z")


def box_mesh():
    v = np.array([[0.5 if i & 4 else -0.5, 0.5 if i & 2 else -0.5, 0.5 if i & 1 else -0.5] for i in range(8)])
    f = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    return v, f


def scene():
    """A grey wall through the back half of the box (visible in every view) and a purple patch in front
    of its lower part (the occlusion cue): no pure red / green / blue / yellow anywhere."""
    g = np.arange(-0.6, 0.6, 0.006)
    gx, gz = np.meshgrid(g, g)
    wall = np.stack([gx.ravel() + 0.05, np.full(gx.size, 0.06), gz.ravel() + 1.0], 1)
    p = np.arange(-0.12, 0.12, 0.006)
    px, pz = np.meshgrid(p, p)
    patch = np.stack([px.ravel() + 0.05, np.full(px.size, -0.16), pz.ravel() + 0.85], 1)
    cols = np.vstack([np.broadcast_to(WALL, wall.shape), np.broadcast_to(PATCH, patch.shape)]).astype(np.uint8)
    return np.vstack([wall, patch]), cols


def renderer(splat, faces=None, **kw):
    pts, cols = scene()
    v, f = box_mesh()
    pose = Camera.look_at([0.3, -2.0, 1.2], [0.05, 0.0, 1.0], [0, 0, 1], K, 320, 240).cam_to_world
    frame = (np.full((240, 320, 3), 90, np.uint8), K, pose)
    return ObservationRenderer(pts, cols, v, f if faces is None else faces, None, [frame, frame], image_size=S,
                               point_radius=0.006, background=BG, cloud_splat=splat, **kw)


def views(r, mode="default"):
    out = r.render_views(STATE, mode=mode, main_frames=[0], aux_frames=[1], ortho_axes=AXES)
    r.release()
    return out


def exact(img, rgb):
    return (img == np.asarray(rgb, np.uint8)).all(-1)


@pytest.mark.parametrize("splat", ["cpu", "gl"])
def test_without_the_asset_its_pixels_show_what_lies_behind_it(splat):
    default = views(renderer(splat))
    no_asset = views(renderer(splat, draw_asset=False))
    # the same state drawn with an asset that has no area (one degenerate triangle): no asset at all
    reference = views(renderer(splat, faces=np.array([[0, 0, 0]])))
    assert [c for c, _ in no_asset] == [c for c, _ in default] == [c for c, _ in reference]
    assert len(default) == 6  # main input, main render, aux render, three orthographic views
    for (cap, d), (_, n), (_, ref) in zip(default[1:], no_asset[1:], reference[1:]):
        asset = (d != ref).any(-1)  # the asset's pixels (shaded or under the green cue) in the default render
        assert asset.sum() > 400, cap
        np.testing.assert_array_equal(n[asset], ref[asset], err_msg=cap)  # now: the cloud or the background
        np.testing.assert_array_equal(n[~asset], d[~asset], err_msg=cap)  # the rest is unchanged
        behind = n[asset]
        cloud_or_bg = exact(behind, WALL) | exact(behind, PATCH) | exact(behind, BG)
        assert cloud_or_bg.mean() > 0.95 and exact(behind, WALL).sum() > 200, cap
    # the input image and the permute_axis asset views keep everything; that mode's main render follows the option
    np.testing.assert_array_equal(no_asset[0][1], default[0][1])
    perm_default = views(renderer(splat), mode="permute_axis")
    perm = views(renderer(splat, draw_asset=False), mode="permute_axis")
    np.testing.assert_array_equal(perm[1][1], no_asset[1][1])
    for (cap, a), (_, b) in zip(perm_default[2:], perm[2:]):
        np.testing.assert_array_equal(a, b, err_msg=cap)


@pytest.mark.parametrize("splat", ["cpu", "gl"])
def test_without_the_gizmo_no_gizmo_colour_is_left_and_the_box_stays(splat):
    default = views(renderer(splat))
    no_gizmo = views(renderer(splat, draw_gizmo=False))
    for (cap, d), (_, n) in zip(default[1:], no_gizmo[1:]):
        # arrows (or a marker, for the axis that points at the viewer) and letters in the default render ...
        assert all(exact(d, c).any() for c in AXIS_COLORS) and sum(exact(d, c).sum() for c in AXIS_COLORS) > 60, cap
        assert not any(exact(n, c).any() for c in AXIS_COLORS), cap  # ... none without the gizmo
        yellow = exact(d, BOX_COLOR)
        assert yellow.sum() > 100 and exact(n, BOX_COLOR)[yellow].all(), cap  # every box pixel stays
        changed = (d != n).any(-1)
        assert 0 < changed.sum() < 0.2 * S * S, cap
    perm_default = views(renderer(splat), mode="permute_axis")
    perm = views(renderer(splat, draw_gizmo=False), mode="permute_axis")
    np.testing.assert_array_equal(perm[1][1], no_gizmo[1][1])
    for (cap, a), (_, b) in zip(perm_default[2:], perm[2:]):
        np.testing.assert_array_equal(a, b, err_msg=cap)  # the asset views keep their gizmo


def _caption_band(caption):
    """The rows and columns ``draw_caption`` blackens: the text patch plus its margins."""
    h, w = _text_patch(caption, 13, (255, 255, 255), 0)[1].shape[:2]
    band = np.zeros((S, S), bool)
    band[: h + 6, : w + 8] = True
    return band


@pytest.mark.parametrize("splat", ["cpu", "gl"])
@pytest.mark.parametrize("mode", ["default", "permute_axis"])
def test_without_captions_only_the_caption_band_changes(splat, mode):
    default = views(renderer(splat), mode)
    bare = views(renderer(splat, draw_captions=False), mode)
    assert [c for c, _ in bare] == [c for c, _ in default]  # the captions are still returned
    for (cap, d), (_, b) in zip(default, bare):
        band = _caption_band(cap)
        np.testing.assert_array_equal(b[~band], d[~band], err_msg=cap)
        assert (d[band] != b[band]).any(-1).mean() > 0.3, cap  # the black band with its text is gone
    np.testing.assert_array_equal(bare[0][1], renderer(splat).input_image(0))  # the plain letterboxed capture

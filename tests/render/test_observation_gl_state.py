"""GL state that ``ObservationRenderer`` shares with other renderers on the context, and the empty cloud."""

import numpy as np
import pytest

from gizmo_gym.pose import PoseState, euler_zxy_matrix
from gizmo_gym.render import Camera, ObservationRenderer

S = 96
BG = (20, 20, 20)
K = np.array([[120.0, 0.0, 63.5], [0.0, 120.0, 47.5], [0.0, 0.0, 1.0]])  # a 128x96 capture
STATE = PoseState(center=[0.0, 0.0, 0.0], rotation=euler_zxy_matrix(20.0, 10.0, -5.0), size=[0.5, 0.35, 0.6])


def _box():
    v = np.array([[0.5 if i & 4 else -0.5, 0.5 if i & 2 else -0.5, 0.5 if i & 1 else -0.5] for i in range(8)])
    f = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    return v, f


def _renderer(points, colors, **kw):
    pose = Camera.look_at([0.3, -2.0, 0.8], [0.0, 0.0, 0.0], [0, 0, 1], K, 128, 96).cam_to_world
    frame = (np.full((96, 128, 3), 90, np.uint8), K, pose)
    return ObservationRenderer(points, colors, *_box(), None, [frame], image_size=S, point_radius=0.01, background=BG, **kw)


def _cloud():
    rng = np.random.default_rng(1)
    p = rng.uniform(-1.0, 1.0, (400, 3)) * [1.0, 0.05, 1.0] + [0.0, 1.5, 0.0]  # a wall behind the box
    return p, rng.integers(0, 256, p.shape).astype(np.uint8)


def test_interleaved_renderers_keep_their_own_asset_colour():
    # the canonical G-buffer program is shared by every renderer of the context: a renderer that bakes
    # an axis after another renderer baked one must still use its own asset colour
    pts, cols = _cloud()
    red = _renderer(pts, cols, asset_color=(230, 40, 40), cloud_splat="cpu")
    blue = _renderer(pts, cols, asset_color=(40, 40, 230), cloud_splat="cpu")
    red.render_views(STATE, ortho_axes=("x",))
    blue.render_views(STATE, ortho_axes=("x",))
    got = red.render_views(STATE, ortho_axes=("y", "z"))[2:]
    alone = _renderer(pts, cols, asset_color=(230, 40, 40), cloud_splat="cpu")
    want = alone.render_views(STATE, ortho_axes=("y", "z"))[2:]
    for (cap, g), (_, w) in zip(got, want):
        np.testing.assert_array_equal(g, w, err_msg=cap)
        reddish = (g[..., 0] > 150) & (g[..., 2] < 100)
        bluish = (g[..., 2] > 150) & (g[..., 0] < 100)
        assert reddish.sum() > 1500 and bluish.sum() < 400, cap  # the asset fills much of the view in red (blue: the gizmo z axis)
    for r in (red, blue, alone):
        r.release()


@pytest.mark.parametrize("axes", [("x", "y", "z"), ()])
def test_empty_cloud_renders_on_the_gl_point_path(axes):
    # no points: the "gl" splat path has no point buffers and falls back to empty layers
    empty_p, empty_c = np.zeros((0, 3)), np.zeros((0, 3), np.uint8)
    gl = _renderer(empty_p, empty_c, cloud_splat="gl").render_views(STATE, ortho_axes=axes)
    cpu = _renderer(empty_p, empty_c, cloud_splat="cpu").render_views(STATE, ortho_axes=axes)
    assert [c for c, _ in gl] == [c for c, _ in cpu]
    np.testing.assert_array_equal(gl[1][1], cpu[1][1])  # the main render: the same GL asset pass on both paths
    main = gl[1][1]
    assert ((main != BG).any(-1)).sum() > 300 and ((main == BG).all(-1)).sum() > 3000  # the asset on the background
    for (cap, g), (_, c) in zip(gl[2:], cpu[2:]):  # orthographic: GL raster vs CPU composite, same picture
        assert ((g != c).any(-1)).mean() < 0.05, cap

"""Geometry of the GizmoAct observation, checked against the cameras' projection (not the rasteriser)."""

import numpy as np
import pytest

from gizmo_gym.errors import RenderError
from gizmo_gym.pose import PoseState, box_corners, euler_zxy_matrix
from gizmo_gym.render import Camera, MeshInstance, ObservationRenderer, render_rgbd
from gizmo_gym.render.overlay import AXIS_COLORS, BOX_COLOR
from gizmo_gym.render.splat import morton_order, splat_points

S = 160
BG = (20, 20, 20)
K = np.array([[300.0, 0.0, 159.5], [0.0, 300.0, 119.5], [0.0, 0.0, 1.0]])  # a 320x240 capture


def box_mesh(lo=(-0.5, -0.5, -0.5), hi=(0.5, 0.5, 0.5)):
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    v = np.array([[hi[0] if i & 4 else lo[0], hi[1] if i & 2 else lo[1], hi[2] if i & 1 else lo[2]] for i in range(8)])
    f = np.array(
        [[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1], [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]]
    )
    return v, f


def l_shape():
    """An L in the local x-z plane, full depth in y: a bar at x < -0.1 plus a foot at z < -0.2."""
    v1, f1 = box_mesh((-0.5, -0.5, -0.5), (-0.1, 0.5, 0.5))
    v2, f2 = box_mesh((-0.1, -0.5, -0.5), (0.5, 0.5, -0.2))
    return np.vstack([v1, v2]), np.vstack([f1, f2 + 8])


def inside_l(x, z):
    return ((x >= -0.5) & (x <= -0.1) & (z >= -0.5) & (z <= 0.5)) | ((x >= -0.1) & (x <= 0.5) & (z >= -0.5) & (z <= -0.2))


def wall_points(y, spacing=0.01, half=1.0, x_range=(-1.0, 1.0)):
    xs = np.arange(x_range[0], x_range[1], spacing)
    zs = np.arange(-half, half, spacing)
    gx, gz = np.meshgrid(xs, zs)
    return np.stack([gx.ravel(), np.full(gx.size, y), gz.ravel() + 1.0], axis=1)


def capture_pose():
    return Camera.look_at([0.0, -2.0, 1.0], [0.0, 0.0, 1.0], [0, 0, 1], K, 320, 240).cam_to_world


def make_renderer(points, colors, verts=None, faces=None, **kw):
    if verts is None:
        verts, faces = box_mesh()
    frame = (np.full((240, 320, 3), 90, np.uint8), K, capture_pose())
    return ObservationRenderer(points, colors, verts, faces, None, [frame], image_size=S, point_radius=0.006, background=BG, **kw)


def far_points():
    p = wall_points(3.0, spacing=0.05)
    return p, np.full(p.shape, 128, np.uint8)


STATE = PoseState(center=[0.05, 0.0, 1.0], rotation=euler_zxy_matrix(25.0, 15.0, -10.0), size=[0.5, 0.35, 0.6])


def color_mask(img, rgb, tol=0):
    return (np.abs(img.astype(int) - np.array(rgb)) <= tol).all(-1)


def test_box_wireframe_lands_on_projected_corners():
    pts, cols = far_points()
    r = make_renderer(pts, cols)
    views = dict(r.render_views(STATE, main_frames=[0], ortho_axes=()))
    img = views["main 0: render"]
    yellow = color_mask(img, BOX_COLOR)
    ys, xs = np.nonzero(yellow)
    uv, _ = r.main_camera(0).world_to_pixels(box_corners(STATE))
    assert len(xs) > 50
    assert abs(xs.min() - uv[:, 0].min()) <= 2.0 and abs(xs.max() - uv[:, 0].max()) <= 2.0
    assert abs(ys.min() - uv[:, 1].min()) <= 2.0 and abs(ys.max() - uv[:, 1].max()) <= 2.0


def test_box_wireframe_in_orthographic_view():
    pts, cols = far_points()
    r = make_renderer(pts, cols)
    views = dict(r.render_views(STATE, main_frames=[0], ortho_axes=("z",)))
    img = next(v for k, v in views.items() if k.startswith("ortho +z"))
    ys, xs = np.nonzero(color_mask(img, BOX_COLOR))
    uv, _ = r.ortho_camera(STATE, "+z").world_to_pixels(box_corners(STATE))
    assert abs(xs.min() - uv[:, 0].min()) <= 2.0 and abs(xs.max() - uv[:, 0].max()) <= 2.0
    assert abs(ys.min() - uv[:, 1].min()) <= 2.0 and abs(ys.max() - uv[:, 1].max()) <= 2.0


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_gizmo_axis_points_along_projected_local_axis(axis):
    pts, cols = far_points()
    r = make_renderer(pts, cols)
    img = dict(r.render_views(STATE, main_frames=[0], ortho_axes=()))["main 0: render"]
    mask = color_mask(img, AXIS_COLORS[axis])
    ys, xs = np.nonzero(mask)
    assert len(xs) > 10
    cam = r.main_camera(0)
    length = 0.75 * STATE.size.max()
    uv, _ = cam.world_to_pixels(np.stack([STATE.center, STATE.center + length * STATE.rotation[:, axis]]))
    expected = uv[1] - uv[0]
    got = np.array([xs.mean(), ys.mean()]) - uv[0]
    cos = got @ expected / (np.linalg.norm(got) * np.linalg.norm(expected))
    assert cos > np.cos(np.deg2rad(8.0)), (got, expected)
    # the arrow reaches the projected tip (its letter sits beyond it), and nothing lies on the other side
    along = ((np.stack([xs, ys], 1) - uv[0]) @ expected) / np.linalg.norm(expected)
    assert along.max() >= np.linalg.norm(expected) - 3.0
    assert along.min() >= -4.0


def _occlusion_setup(wall_y):
    # the wall covers only x < 0 (the left half of the view); asset box at the origin-ish
    wall = wall_points(wall_y, spacing=0.004, half=0.6, x_range=(-0.8, 0.0))
    cols = np.full(wall.shape, 128, np.uint8)
    r = make_renderer(wall, cols)
    state = PoseState(center=[0.0, 0.0, 1.0], rotation=np.eye(3), size=[0.6, 0.4, 0.5])
    img = dict(r.render_views(state, main_frames=[0], ortho_axes=()))["main 0: render"]
    cam = r.main_camera(0)
    v, f = box_mesh()
    _, _, ids = render_rgbd([MeshInstance(v * state.size + state.center, f)], cam)
    _, wall_depth = splat_points(wall, cols, cam, point_radius=r.point_radius)
    return img, ids == 0, wall_depth > 0, r


def _dilate(m):
    out = m.copy()
    out[1:] |= m[:-1]
    out[:-1] |= m[1:]
    out[:, 1:] |= m[:, :-1]
    out[:, :-1] |= m[:, 1:]
    return out


def test_occlusion_cue_exactly_where_points_are_in_front():
    img, asset, wall, _ = _occlusion_setup(wall_y=-0.5)  # wall between camera (y=-2) and asset
    cue_color = np.rint(128 * (1 - 0.45) + np.array([0, 255, 0]) * 0.45)
    green = color_mask(img, cue_color, tol=1)
    expected = asset & wall
    overlay = color_mask(img, BOX_COLOR) | np.any([color_mask(img, c) for c in AXIS_COLORS + ((0, 0, 0),)], axis=0)
    assert expected.sum() > 500
    assert not (green & ~_dilate(expected)).any()  # nowhere outside (up to a boundary pixel)
    missing = expected & ~green & ~_dilate(overlay)
    assert missing.sum() <= 0.01 * expected.sum()
    # the right half of the asset (no wall in front) is drawn as the asset, not green
    assert (asset & ~wall & ~green).sum() > 0.9 * (asset & ~wall).sum()


def test_no_occlusion_cue_when_points_are_behind():
    img, asset, wall, _ = _occlusion_setup(wall_y=0.6)  # wall behind the asset
    cue_color = np.rint(128 * (1 - 0.45) + np.array([0, 255, 0]) * 0.45)
    assert (asset & wall).sum() > 500
    assert not color_mask(img, cue_color, tol=1).any()
    # and the wall still shows around the asset
    assert color_mask(img, (128, 128, 128)).sum() > 500


def _asset_pixels(img):
    # asset-only view: anything that is neither background, overlay nor caption band
    m = ~color_mask(img, BG)
    over = color_mask(img, BOX_COLOR) | np.any([color_mask(img, c) for c in AXIS_COLORS + ((0, 0, 0),)], axis=0)
    return m & ~over, _dilate(_dilate(over))


@pytest.mark.parametrize("splat", ["cpu", "gl"])  # cpu: canonical G-buffer composite; gl: asset drawn by GL
def test_orthographic_silhouettes_of_an_l_shape(splat):
    pts, cols = far_points()
    v, f = l_shape()
    r = make_renderer(pts, cols, v, f, cloud_splat=splat)
    state = PoseState(center=[0.0, 0.2, 1.1], rotation=euler_zxy_matrix(30.0, -20.0, 40.0), size=[0.4, 0.3, 0.5])
    views = r.render_views(state, mode="permute_axis", main_frames=[0])
    assert [c.split(" |")[0] for c, _ in views[2:]] == ["asset +x", "asset -x", "asset +y", "asset -y", "asset +z", "asset -z"]
    vv, uu = np.mgrid[0:S, 0:S]
    for caption, img in views[2:]:
        axis = caption.split()[1]
        cam = r.ortho_camera(state, axis)
        # pixel centre -> camera plane -> canonical asset coordinates (camera projection, not GL)
        a = cam.pixels_per_metre
        pc = np.stack([(uu - (S - 1) / 2) / a, (vv - (S - 1) / 2) / a, np.full(uu.shape, 1.0)], -1).reshape(-1, 3)
        world = pc @ cam.cam_to_world[:3, :3].T + cam.cam_to_world[:3, 3]
        local = ((world - state.center) @ state.rotation) / state.size
        x, y, z = local[:, 0], local[:, 1], local[:, 2]
        if axis[1] == "y":
            exp = inside_l(x, z)
        elif axis[1] == "x":
            exp = (np.abs(y) <= 0.5) & (np.abs(z) <= 0.5)
        else:
            exp = (np.abs(x) <= 0.5) & (np.abs(y) <= 0.5)
        exp = exp.reshape(S, S)
        got, near_overlay = _asset_pixels(img)
        band = np.zeros_like(got)
        band[:22] = True  # caption
        care = ~near_overlay & ~band
        boundary = _dilate(exp) & _dilate(~exp)
        wrong = (got != exp) & care & ~boundary
        assert wrong.sum() <= 3, (caption, wrong.sum())
        assert exp[care].sum() > 500
        if axis[1] == "y":  # asymmetric: the mirror image must not match
            mirrored = exp[:, ::-1]
            assert ((got != mirrored) & care & ~boundary).sum() > 300


def test_identical_state_renders_identical_pixels():
    rng = np.random.default_rng(3)
    pts = rng.uniform([-1, -0.8, 0.3], [1, 0.8, 1.7], (5000, 3))
    cols = rng.integers(0, 255, pts.shape).astype(np.uint8)
    r = make_renderer(pts, cols)
    a = r.render_views(STATE, main_frames=[0], aux_frames=[0])
    b = r.render_views(STATE, main_frames=[0], aux_frames=[0])
    r2 = make_renderer(pts, cols)
    c = r2.render_views(STATE, main_frames=[0], aux_frames=[0])
    assert [x for x, _ in a] == [x for x, _ in b] == [x for x, _ in c]
    for (_, ia), (_, ib), (_, ic) in zip(a, b, c):
        assert np.array_equal(ia, ib) and np.array_equal(ia, ic)
    moved = r.render_views(PoseState(STATE.center + [0.05, 0, 0], STATE.rotation, STATE.size), main_frames=[0])
    assert not np.array_equal(moved[1][1], a[1][1])


def test_view_list_shapes_and_captions():
    pts, cols = far_points()
    r = make_renderer(pts, cols)
    views = r.render_views(STATE, main_frames=[0], aux_frames=[0], ortho_axes=("x", "y", "z"))
    caps = [c for c, _ in views]
    assert caps[:3] == ["main 0: input", "main 0: render", "aux 0: render"]
    assert [c.split(" |")[0] for c in caps[3:]] == ["ortho +x", "ortho +y", "ortho +z"]
    for _, img in views:
        assert img.shape == (S, S, 3) and img.dtype == np.uint8
        assert color_mask(img[:5, :5], (0, 0, 0)).all()  # the caption band
    # the input is the capture letterboxed: 320x240 -> 160x120 centred, bars of 20 rows
    inp = views[0][1]
    assert (inp[150:] == 0).all() and (inp[30:130, 40:120] == 90).all()
    perm = r.render_views(STATE, mode="permute_axis", main_frames=[0])
    assert len(perm) == 8


def test_permute_axis_cache_is_keyed_on_size():
    pts, cols = far_points()
    r = make_renderer(pts, cols)
    a = r.render_views(STATE, mode="permute_axis", main_frames=[0])
    # rotation and position do not change asset-only views along the local axes
    other = PoseState(STATE.center + 0.1, np.eye(3), STATE.size)
    b = r.render_views(other, mode="permute_axis", main_frames=[0])
    r2 = make_renderer(pts, cols)
    c = r2.render_views(other, mode="permute_axis", main_frames=[0])
    for (_, ib), (_, ic) in zip(b[2:], c[2:]):
        assert np.array_equal(ib, ic)
    for (_, ia), (_, ib) in zip(a[2:], b[2:]):
        assert np.array_equal(ia, ib)
    # a new aspect ratio (same centre and rotation as ``other``) changes the views, and the renderer that
    # drew ``other`` just before draws exactly what a fresh one does
    stretched = PoseState(other.center, other.rotation, other.size * [1.6, 1.0, 0.6])
    d = r.render_views(stretched, mode="permute_axis", main_frames=[0])
    e = make_renderer(pts, cols).render_views(stretched, mode="permute_axis", main_frames=[0])
    for (cap, ib), (_, id_), (_, ie) in zip(b[2:], d[2:], e[2:]):
        assert np.array_equal(id_, ie), cap
        assert (ib != id_).any(-1).sum() > 100, cap


def test_gl_point_path_matches_geometry():
    img_cpu, asset, wall, _ = _occlusion_setup(wall_y=-0.5)
    wall_pts = wall_points(-0.5, spacing=0.004, half=0.6, x_range=(-0.8, 0.0))
    r = make_renderer(wall_pts, np.full(wall_pts.shape, 128, np.uint8), cloud_splat="gl")
    state = PoseState(center=[0.0, 0.0, 1.0], rotation=np.eye(3), size=[0.6, 0.4, 0.5])
    img = dict(r.render_views(state, main_frames=[0], ortho_axes=("x",)))["main 0: render"]
    cue_color = np.rint(128 * (1 - 0.45) + np.array([0, 255, 0]) * 0.45)
    green = color_mask(img, cue_color, tol=1)
    expected = asset & wall
    overlay = color_mask(img, BOX_COLOR) | np.any([color_mask(img, c) for c in AXIS_COLORS + ((0, 0, 0),)], axis=0)
    assert green.sum() >= 0.95 * (expected & ~_dilate(overlay)).sum() > 300
    assert not (green & ~_dilate(_dilate(expected))).any()


def test_release_and_rerender():
    pts, cols = far_points()
    r = make_renderer(pts, cols)
    a = r.render_views(STATE, main_frames=[0])
    r.release()
    b = r.render_views(STATE, main_frames=[0])
    for (_, ia), (_, ib) in zip(a, b):
        assert np.array_equal(ia, ib)
    r.release()


def test_bad_arguments_raise_render_error():
    pts, cols = far_points()
    r = make_renderer(pts, cols)
    with pytest.raises(RenderError):
        r.render_views(STATE, mode="topdown", main_frames=[0])
    with pytest.raises(RenderError):
        r.render_views(STATE, main_frames=[3])
    with pytest.raises(RenderError):
        r.render_views(STATE, main_frames=[0], ortho_axes=("w",))
    with pytest.raises(RenderError):
        ObservationRenderer(pts, cols[:5], *box_mesh(), None, [], image_size=S)
    with pytest.raises(RenderError):
        ObservationRenderer(pts, cols, *box_mesh(), None, [], image_size=10)


def test_morton_order_is_a_locality_preserving_permutation():
    rng = np.random.default_rng(0)
    p = rng.uniform(0, 1, (20000, 3))
    o = morton_order(p)
    assert np.array_equal(np.sort(o), np.arange(len(p)))
    step_sorted = np.linalg.norm(np.diff(p[o], axis=0), axis=1).mean()
    step_random = np.linalg.norm(np.diff(p, axis=0), axis=1).mean()
    assert step_sorted < 0.2 * step_random


def _ellipsoid(subdivisions):
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=subdivisions)
    v = m.vertices * [1.0, 0.8, 1.2]  # not a sphere: steep walls and grazing views in every ortho view
    return (v - v.min(0)) / (v.max(0) - v.min(0)) - 0.5, m.faces


@pytest.mark.parametrize("splat", ["cpu", "gl"])
def test_asset_on_its_own_surface_points_shows_almost_no_cue(splat):
    """At the target pose the object's own (noisy) surface points must not paint the asset green."""
    from gizmo_gym.pose import transform_points

    state = PoseState(center=[0.05, 0.1, 1.0], rotation=euler_zxy_matrix(20.0, 10.0, -15.0), size=[0.3, 0.22, 0.26])
    v, f = _ellipsoid(3)
    fine, _ = _ellipsoid(5)
    rng = np.random.default_rng(0)
    own = transform_points(state, fine) + rng.normal(0.0, 0.001, (len(fine), 3))  # 1 mm depth noise
    back = wall_points(3.0, spacing=0.05)
    pts = np.vstack([own, back])
    cols = np.full(pts.shape, 128, np.uint8)
    frame = (np.full((240, 320, 3), 90, np.uint8), K, capture_pose())
    MAG = (255, 0, 255)

    def cue_fraction(**tol):
        r = ObservationRenderer(pts, cols, v, f, None, [frame], image_size=S, background=BG, cloud_splat=splat,
                                occlusion_color=MAG, occlusion_alpha=1.0, **tol)
        bare = ObservationRenderer(back, cols[: len(back)], v, f, None, [frame], image_size=S, background=BG, cloud_splat=splat)
        out = []
        for (cap, img), (_, ref) in zip(r.render_views(state)[1:], bare.render_views(state)[1:]):
            asset = ~color_mask(ref, BG) & ~color_mask(ref, (128, 128, 128))
            out.append(color_mask(img, MAG).sum() / max(asset.sum(), 1))
        return np.array(out)

    with_tol = cue_fraction()
    assert (with_tol <= 0.01).all()
    # the same scene with no tolerance at all does light up: the check above can fail
    bare_cue = cue_fraction(occlusion_tolerance=0.0, occlusion_rel_tolerance=0.0, occlusion_spacing_tolerance=0.0, occlusion_slope_cap=0.0)
    assert bare_cue.max() > 0.05


def test_occlusion_tolerance_scales_with_the_object():
    pts, cols = far_points()
    r = make_renderer(pts, cols, occlusion_tolerance=0.002, occlusion_rel_tolerance=0.1, occlusion_spacing_tolerance=0.0, occlusion_slope_cap=0.5)
    small = PoseState(STATE.center, np.eye(3), [0.1, 0.2, 0.3])
    big = PoseState(STATE.center, np.eye(3), [1.0, 2.0, 3.0])
    for axis, i in (("+x", 0), ("-y", 1), ("+z", 2)):
        tol, cap = r.occlusion_tolerance(small, r.ortho_camera(small, axis))
        assert tol == pytest.approx(0.1 * small.size[i]) and cap == pytest.approx(0.5 * small.size[i])
        assert r.occlusion_tolerance(big, r.ortho_camera(big, axis))[0] == pytest.approx(0.1 * big.size[i])
    tiny = PoseState(STATE.center, np.eye(3), [0.01, 0.01, 0.01])
    assert r.occlusion_tolerance(tiny, r.main_camera(0))[0] == pytest.approx(0.002)  # the floor


def test_canonical_composite_matches_direct_gl_render():
    """Orthographic asset views resampled from the G-buffers equal GL's own render up to the silhouette rim."""
    pts, cols = far_points()
    v, f = _ellipsoid(3)
    vcol = (np.clip(v + 0.5, 0, 1) * 200 + 30).astype(np.uint8)  # vertex colours: the colour G-buffer path
    state = PoseState(center=[0.0, 0.1, 1.0], rotation=euler_zxy_matrix(35.0, -20.0, 10.0), size=[0.5, 0.2, 0.35])
    frame = (np.full((240, 320, 3), 90, np.uint8), K, capture_pose())
    views = {}
    for splat in ("cpu", "gl"):
        r = ObservationRenderer(pts, cols, v, f, vcol, [frame], image_size=S, point_radius=0.006, background=BG, cloud_splat=splat)
        views[splat] = r.render_views(state, mode="permute_axis", main_frames=[0])[2:]
    for (cap, a), (_, b) in zip(views["cpu"], views["gl"]):
        diff = np.abs(a.astype(int) - b.astype(int)).max(-1)
        rim = _dilate(color_mask(a, BG)) & _dilate(~color_mask(a, BG))
        # the silhouettes agree up to the one-pixel rim
        assert not (color_mask(a, BG) != color_mask(b, BG))[~rim].any(), cap
        # the shading agrees: only pixels next to an internal facet edge (shifted by < 1/2 px) differ
        n_asset = (~color_mask(b, BG)).sum()
        assert diff[~rim].mean() < 0.5 and (diff[~rim] > 3).sum() <= 0.03 * n_asset, (cap, diff[~rim].mean(), (diff[~rim] > 3).sum())

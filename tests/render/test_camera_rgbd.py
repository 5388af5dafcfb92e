"""Camera conventions and ``render_rgbd`` geometry, checked against the camera's own projection."""

import numpy as np
import pytest

from gizmo_gym.errors import RenderError
from gizmo_gym.render import Camera, MeshInstance, OrthoCamera, get_context, release_context, render_rgbd

K64 = np.array([[80.0, 0.0, 31.5], [0.0, 80.0, 23.5], [0.0, 0.0, 1.0]])


def _quad(x0, x1, y0, y1, z, color=(200, 100, 50)):
    v = np.array([[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]], dtype=float)
    return MeshInstance(v, np.array([[0, 1, 2], [0, 2, 3]]), color=color)


def test_projection_follows_K_and_pose():
    rng = np.random.default_rng(0)
    pose = np.eye(4)
    pose[:3, 3] = [0.3, -0.2, 0.1]
    cam = Camera(K64, pose, 64, 48)
    pts = rng.uniform(-1, 1, (20, 3)) + [0, 0, 3]
    uv, z = cam.world_to_pixels(pts)
    pc = pts - pose[:3, 3]
    assert np.allclose(z, pc[:, 2])
    assert np.allclose(uv[:, 0], 80 * pc[:, 0] / pc[:, 2] + 31.5)
    assert np.allclose(uv[:, 1], 80 * pc[:, 1] / pc[:, 2] + 23.5)


def test_look_at_is_opencv_convention():
    cam = Camera.look_at([0, -2, 0], [0, 0, 0], [0, 0, 1], K64, 64, 48)
    uv, z = cam.world_to_pixels([[0, 0, 0], [0.5, 0, 0], [0, 0, 0.5]])
    assert np.isclose(z[0], 2.0)
    assert np.allclose(uv[0], [31.5, 23.5])
    assert uv[1, 0] > uv[0, 0]  # world +x appears to the right
    assert uv[2, 1] < uv[0, 1]  # world up appears higher (smaller row)


def test_pixel_centres_are_integers():
    # A quad whose projected left/right edges are u = 10.2 and u = 20.2: with integer pixel centres it
    # covers columns 11..20; with half-integer centres it would cover 10..19.
    cam = Camera(K64, np.eye(4), 64, 48)
    z = 2.0
    u_to_x = lambda u: (u - 31.5) * z / 80.0
    v_to_y = lambda v: (v - 23.5) * z / 80.0
    _, depth, ids = render_rgbd([_quad(u_to_x(10.2), u_to_x(20.2), v_to_y(5.2), v_to_y(9.2), z)], cam)
    cols = np.nonzero((ids == 0).any(axis=0))[0]
    rows = np.nonzero((ids == 0).any(axis=1))[0]
    assert cols.tolist() == list(range(11, 21))
    assert rows.tolist() == list(range(6, 10))


def test_plane_depth_exact_and_background_zero():
    cam = Camera(K64, np.eye(4), 64, 48)
    rgb, depth, ids = render_rgbd([_quad(-0.3, 0.3, -0.2, 0.2, 1.7)], cam, background=(1, 2, 3))
    inside = ids == 0
    assert inside.sum() > 100
    ulp = np.spacing(np.float32(1.7))
    assert np.all(np.abs(depth[inside] - np.float32(1.7)) <= 2 * ulp)  # float32 precision
    assert np.all(depth[~inside] == 0) and np.all(rgb[~inside] == [1, 2, 3])
    assert rgb.dtype == np.uint8 and depth.dtype == np.float32 and ids.dtype == np.int32


def test_tilted_plane_depth_matches_ray_intersection():
    # plane through (0, 0, 2) with normal (0.3, 0, -1): z = 2 + 0.3 x  -> along pixel ray z = 2 / (1 - 0.3 x/z)
    cam = Camera(K64, np.eye(4), 64, 48)
    xs = np.array([-1.0, 1.0, 1.0, -1.0])
    ys = np.array([-1.0, -1.0, 1.0, 1.0])
    v = np.stack([xs, ys, 2.0 + 0.3 * xs], axis=1)
    _, depth, ids = render_rgbd([MeshInstance(v, np.array([[0, 1, 2], [0, 2, 3]]))], cam)
    vv, uu = np.mgrid[0:48, 0:64]
    a = (uu - 31.5) / 80.0  # x / z along the ray
    expected = 2.0 / (1.0 - 0.3 * a)
    m = ids == 0
    assert m.all()
    assert np.allclose(depth[m], expected[m], rtol=1e-5)


def test_ids_match_projected_silhouette_and_nearest_wins():
    rng = np.random.default_rng(1)
    cam = Camera.look_at([0.2, -1.5, 0.7], [0, 0, 0], [0, 0, 1], K64, 64, 48)
    tri = rng.uniform(-0.4, 0.4, (3, 3))
    far_quad = MeshInstance(np.array([[-3, 2, -3], [3, 2, -3], [3, 2, 3], [-3, 2, 3.0]]), np.array([[0, 1, 2], [0, 2, 3]]))
    _, depth, ids = render_rgbd([far_quad, MeshInstance(tri, np.array([[0, 1, 2]]))], cam)
    uv, _ = cam.world_to_pixels(tri)
    vv, uu = np.mgrid[0:48, 0:64]
    p = np.stack([uu, vv], -1).astype(float)

    def edge(a, b):
        return (b[0] - a[0]) * (p[..., 1] - a[1]) - (b[1] - a[1]) * (p[..., 0] - a[0])

    e = np.stack([edge(uv[0], uv[1]), edge(uv[1], uv[2]), edge(uv[2], uv[0])])
    inside = (e > 0).all(0) | (e < 0).all(0)
    lengths = [np.linalg.norm(uv[(i + 1) % 3] - uv[i]) for i in range(3)]
    dist = np.min(np.abs(e) / np.array(lengths)[:, None, None], axis=0)
    clear = dist > 0.01
    assert inside.sum() > 20
    assert np.array_equal(ids[clear & inside] == 1, np.ones((clear & inside).sum(), bool))
    assert not (ids[clear & ~inside] == 1).any()
    assert (ids[clear & ~inside] == 0).all()  # the far quad fills the rest


def test_vertex_colors_and_lambert_shading():
    cam = Camera(K64, np.eye(4), 64, 48)
    q = _quad(-1, 1, -1, 1, 2.0)
    q.vertex_colors = np.array([[255, 0, 0]] * 4, dtype=np.uint8)
    facing = render_rgbd([q], cam, light_dir=[0, 0, -1], ambient=0.2)[0]
    assert np.all(facing[24, 32] == [255, 0, 0])
    grazing = render_rgbd([q], cam, light_dir=[1, 0, 0], ambient=0.2)[0]
    assert abs(int(grazing[24, 32, 0]) - 51) <= 1 and grazing[24, 32, 1] == 0


def test_orthographic_camera_geometry():
    cam = OrthoCamera(np.eye(4), half_width=1.0, width=40, height=40)
    _, depth, ids = render_rgbd([_quad(-0.5, 0.5, -0.25, 0.25, 3.0)], cam)
    cols = np.nonzero((ids == 0).any(axis=0))[0]
    rows = np.nonzero((ids == 0).any(axis=1))[0]
    # x in [-0.5, 0.5] -> u in [9.5, 29.5]: centres 10..29 (edge at 9.5 follows GL's tie rule)
    assert cols.min() in (9, 10) and cols.max() in (29, 30) and abs(len(cols) - 20) <= 1
    assert abs(len(rows) - 10) <= 1
    assert np.all(np.abs(depth[ids == 0] - 3.0) <= 2 * np.spacing(np.float32(3.0)))


def test_letterboxed_camera_maps_pixels_consistently():
    cam = Camera(np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]]), np.eye(4), 640, 480)
    sq, (x0, y0, nw, nh) = cam.scaled_to(448)
    assert (nw, nh, x0, y0) == (448, 336, 0, 56)
    pts = np.array([[0.0, 0.0, 2.0], [0.3, -0.2, 1.5]])
    uv, _ = cam.world_to_pixels(pts)
    uv2, _ = sq.world_to_pixels(pts)
    assert np.allclose(uv2[:, 0], (uv[:, 0] + 0.5) * 0.7 - 0.5 + x0)
    assert np.allclose(uv2[:, 1], (uv[:, 1] + 0.5) * 0.7 - 0.5 + y0)
    # the image corners map to the letterboxed corners
    corner = np.array([[-0.5, -0.5]])
    assert np.allclose((corner + 0.5) * 0.7 - 0.5 + [x0, y0], [[-0.5, 55.5]])


def test_bad_inputs_raise_render_error():
    cam = Camera(K64, np.eye(4), 64, 48)
    with pytest.raises(RenderError):
        Camera(np.eye(2), np.eye(4), 64, 48)
    with pytest.raises(RenderError):
        Camera(K64, np.diag([1, 1, -1, 1.0]), 64, 48)
    with pytest.raises(RenderError):
        render_rgbd([MeshInstance(np.zeros((3, 3)), np.array([[0, 1, 5]]))], cam)
    with pytest.raises(RenderError):
        render_rgbd([MeshInstance(np.full((3, 3), np.nan), np.array([[0, 1, 2]]))], cam)
    with pytest.raises(RenderError):
        render_rgbd([], cam, ambient=2.0)


def test_context_is_shared_and_recreated_after_release():
    ctx = get_context()
    assert ctx is get_context()
    release_context()
    ctx2 = get_context()
    assert ctx2 is not ctx and ctx2 is get_context()  # a fresh context, shared again
    cam = Camera(K64, np.eye(4), 64, 48)
    _, depth, _ = render_rgbd([_quad(-1, 1, -1, 1, 2.0)], cam)
    assert abs(depth[24, 32] - 2.0) <= 2 * np.spacing(np.float32(2.0))

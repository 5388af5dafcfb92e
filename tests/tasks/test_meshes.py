"""Triangle areas and area-uniform surface sampling."""

import numpy as np

from gizmo_gym.tasks.meshes import sample_surface, triangle_areas


def test_triangle_areas_and_area_weighted_samples():
    # a 3-4-5 right triangle (area 6) and a unit right triangle (area 0.5), far apart
    v = np.array([[0, 0, 0], [3, 0, 0], [0, 4, 0], [10, 0, 0], [11, 0, 0], [10, 0, 1.0]])
    f = np.array([[0, 1, 2], [3, 4, 5]])
    assert triangle_areas(v, f).tolist() == [6.0, 0.5]
    pts = sample_surface(v, f, 13_000, np.random.default_rng(0))
    on_big = pts[:, 0] < 5
    assert abs(on_big.mean() - 12 / 13) < 0.01  # by area
    big = pts[on_big]
    assert np.allclose(big[:, 2], 0) and (big[:, 0] / 3 + big[:, 1] / 4 <= 1 + 1e-12).all()  # inside the triangle
    assert abs(big[:, 0].mean() - 1.0) < 0.03 and abs(big[:, 1].mean() - 4 / 3) < 0.04  # uniform: the centroid

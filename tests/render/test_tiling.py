"""``tile_images``: the grid layout and the fill of the empty cells (its docstring example: tests/test_doctests.py)."""

import numpy as np
import pytest

from gizmo_gym.render import tile_images


def _img(v, h=3, w=2):
    return np.full((h, w, 3), v, np.uint8) + np.arange(h * w * 3, dtype=np.uint8).reshape(h, w, 3)


def test_rows_left_to_right_then_top_down_with_fill():
    imgs = [_img(10 * k) for k in range(6)]
    grid = tile_images(imgs, per_row=4, fill=7)
    assert grid.shape == (6, 8, 3) and grid.dtype == np.uint8
    for k, im in enumerate(imgs):
        r, c = divmod(k, 4)
        np.testing.assert_array_equal(grid[3 * r : 3 * r + 3, 2 * c : 2 * c + 2], im)
    assert (grid[3:, 4:] == 7).all()


def test_fewer_images_than_a_row_make_one_row_that_wide():
    grid = tile_images([_img(0), _img(50)], per_row=4)
    assert grid.shape == (3, 4, 3)
    np.testing.assert_array_equal(grid[:, 2:], _img(50))


def test_rejects_mismatched_or_no_images():
    with pytest.raises(ValueError, match="images\\[1\\]"):
        tile_images([_img(0), _img(0, h=4)])
    with pytest.raises(ValueError, match="at least one"):
        tile_images([])
    with pytest.raises(ValueError, match="per_row"):
        tile_images([_img(0)], per_row=0)

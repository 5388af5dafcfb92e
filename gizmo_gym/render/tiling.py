"""``tile_images``: equally sized images laid out in rows, as one picture (composites, figures, reports)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

__all__ = ["tile_images"]


def tile_images(images: Sequence[np.ndarray], per_row: int = 4, fill: int = 0) -> np.ndarray:
    """Lay ``images`` out left to right in rows of ``per_row``, top row first.

    Args:
        images: equally shaped ``(h, w, c)`` (or ``(h, w)``) arrays of one dtype.
        per_row: images per row; the grid is ``min(per_row, n)`` images wide and ``ceil(n / per_row)`` high.
        fill: value of the cells after the last image in the bottom row.

    Returns:
        ``(rows * h, cols * w, ...)`` array of the images' dtype.

    Raises:
        ValueError: no images, ``per_row < 1``, or images of different shapes or dtypes.

    Example:
        >>> imgs = [np.full((2, 3), v, np.uint8) for v in (1, 2, 3)]
        >>> tile_images(imgs, per_row=2, fill=9)
        array([[1, 1, 1, 2, 2, 2],
               [1, 1, 1, 2, 2, 2],
               [3, 3, 3, 9, 9, 9],
               [3, 3, 3, 9, 9, 9]], dtype=uint8)
    """
    imgs = [np.asarray(im) for im in images]
    if not imgs:
        raise ValueError("tile_images needs at least one image")
    if int(per_row) != per_row or per_row < 1:
        raise ValueError(f"per_row must be a positive integer, got {per_row!r}")
    first = imgs[0]
    for i, im in enumerate(imgs):
        if im.shape != first.shape or im.dtype != first.dtype:
            raise ValueError(f"images[{i}] is {im.dtype} {im.shape}, images[0] is {first.dtype} {first.shape}")
    per_row = int(per_row)
    cols = min(per_row, len(imgs))
    rows = -(-len(imgs) // per_row)
    h, w = first.shape[:2]
    grid = np.full((rows * h, cols * w) + first.shape[2:], fill, dtype=first.dtype)
    for i, im in enumerate(imgs):
        r, c = divmod(i, per_row)
        grid[r * h : (r + 1) * h, c * w : (c + 1) * w] = im
    return grid

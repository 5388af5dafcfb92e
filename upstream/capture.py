"""Posed RGB-D captures for the upstream adapter: the container and a loader for the 7-Scenes layout.

A ``PosedCapture`` holds what Sec. 2.2 takes as input, ``{(I_i, D_i, K_i, T_i)}``: colour images
(optional), z-depth in metres (0 = invalid), per-frame pinhole intrinsics and camera-to-world poses.
``load_7scenes`` reads the Microsoft 7-Scenes layout (``frame-NNNNNN.depth.png`` uint16 millimetres with
65535 = invalid, ``frame-NNNNNN.pose.txt`` 4x4 camera-to-world, ``camera-intrinsics.txt``) in place;
it never copies the data. Imports numpy, pillow and the project's errors.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from upstream.errors import CaptureError

__all__ = ["PosedCapture", "load_7scenes", "INVALID_DEPTH_MM"]

INVALID_DEPTH_MM = 65535  #: 7-Scenes marks missing depth with this value (0 is also treated as missing).


@dataclass
class PosedCapture:
    """A posed RGB-D sequence.

    Attributes:
        depths: (N, H, W) float32 z-depth, metres, 0 = invalid.
        intrinsics: (N, 3, 3) float64 pinhole matrices of the depth maps.
        poses: (N, 4, 4) float64 camera-to-world.
        colors: (N, H', W', 3) uint8 or None (colour may have its own resolution).
        frame_ids: (N,) int identifiers of the frames in the source (e.g. file numbers).
        name: a label for reports.
    """

    depths: np.ndarray
    intrinsics: np.ndarray
    poses: np.ndarray
    colors: np.ndarray | None = None
    frame_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    name: str = "capture"

    def __post_init__(self) -> None:
        n = len(self.depths)
        if self.depths.ndim != 3 or n < 1:
            raise CaptureError(f"depths must be (N, H, W) with N >= 1, got {np.shape(self.depths)}")
        if np.shape(self.intrinsics) == (3, 3):
            self.intrinsics = np.broadcast_to(np.asarray(self.intrinsics, float), (n, 3, 3)).copy()
        if np.shape(self.intrinsics) != (n, 3, 3) or np.shape(self.poses) != (n, 4, 4):
            raise CaptureError(f"capture of {n} frames needs (N, 3, 3) intrinsics and (N, 4, 4) poses, got "
                               f"{np.shape(self.intrinsics)} and {np.shape(self.poses)}")
        if self.colors is not None and len(self.colors) != n:
            raise CaptureError(f"capture has {n} depth maps but {len(self.colors)} colour images")
        if len(self.frame_ids) == 0:
            self.frame_ids = np.arange(n)

    def __len__(self) -> int:
        return len(self.depths)

    def subset(self, indices) -> "PosedCapture":
        """The frames at ``indices``, in that order."""
        idx = np.asarray(list(indices), dtype=int)
        return PosedCapture(self.depths[idx], self.intrinsics[idx], self.poses[idx],
                            None if self.colors is None else self.colors[idx], self.frame_ids[idx], self.name)


def _read_matrix(path: Path, shape: tuple[int, int]) -> np.ndarray:
    try:
        m = np.loadtxt(path, dtype=np.float64)
    except (OSError, ValueError) as err:
        raise CaptureError(f"cannot read a {shape} matrix from {path}: {err}") from None
    if m.shape != shape or not np.isfinite(m).all():
        raise CaptureError(f"{path} must hold a finite {shape} matrix, got shape {m.shape}")
    return m


def load_7scenes(root, *, step: int = 1, max_frames: int | None = None, downsample: int = 1,
                 load_color: bool = False) -> PosedCapture:
    """Load a 7-Scenes-layout sequence from ``root``.

    Args:
        root: folder with ``frame-*.depth.png``, ``frame-*.pose.txt`` and ``camera-intrinsics.txt``.
        step: keep every ``step``-th frame (after sorting by frame number).
        max_frames: keep at most this many frames (after ``step``).
        downsample: integer factor; depth keeps pixels ``(f r, f c)`` (nearest, never mixing depths
            across edges) and the intrinsics are scaled to match (``fx/f``, ``cx/f``, ...).
        load_color: also read ``frame-*.color.jpg`` (downsampled the same way).

    Returns:
        A ``PosedCapture`` with depth in metres (0 = invalid).

    Raises:
        CaptureError: missing folder or files, unreadable or inconsistent content.
    """
    from PIL import Image

    root = Path(root)
    if not root.is_dir():
        raise CaptureError(f"capture folder {root} does not exist")
    depth_files = sorted(root.glob("frame-*.depth.png"))
    if not depth_files:
        raise CaptureError(f"no frame-*.depth.png files in {root}")
    if step < 1 or downsample < 1:
        raise CaptureError(f"step and downsample must be >= 1, got {step}, {downsample}")
    depth_files = depth_files[::step]
    if max_frames is not None:
        depth_files = depth_files[: int(max_frames)]
    k = _read_matrix(root / "camera-intrinsics.txt", (3, 3))
    f = int(downsample)
    k_ds = k.copy()
    k_ds[:2] /= f
    depths, poses, colors, ids = [], [], [], []
    for p in depth_files:
        stem = p.name[: -len(".depth.png")]
        try:
            raw = np.asarray(Image.open(p))
        except OSError as err:
            raise CaptureError(f"cannot read depth image {p}: {err}") from None
        if raw.ndim != 2:
            raise CaptureError(f"{p} must be a single-channel uint16 depth image, got shape {raw.shape}")
        raw = raw[::f, ::f]
        d = raw.astype(np.float32) / 1000.0
        d[(raw == INVALID_DEPTH_MM) | (raw == 0)] = 0.0
        depths.append(d)
        poses.append(_read_matrix(root / f"{stem}.pose.txt", (4, 4)))
        if load_color:
            try:
                colors.append(np.asarray(Image.open(root / f"{stem}.color.jpg").convert("RGB"))[::f, ::f])
            except OSError as err:
                raise CaptureError(f"cannot read colour image for {stem}: {err}") from None
        ids.append(int(stem.split("-")[1]))
    shapes = {d.shape for d in depths}
    if len(shapes) != 1:
        raise CaptureError(f"depth images in {root} have different sizes: {sorted(shapes)}")
    return PosedCapture(depths=np.stack(depths), intrinsics=np.broadcast_to(k_ds, (len(depths), 3, 3)).copy(),
                        poses=np.stack(poses), colors=np.stack(colors) if load_color else None,
                        frame_ids=np.asarray(ids), name=root.name)

"""Object discovery behind the ``Detector`` protocol (paper Sec. 2.2: per keyframe, category, 2D box or
mask and 3D box per object).

- ``GeometricDetector``: works on any capture from geometry alone. It back-projects the frame's depth,
  finds horizontal support planes (height-histogram peaks along ``up``), removes their inliers and
  everything below the lowest one, clusters the rest on a voxel grid and keeps clusters that rest on a
  support plane and have object-like size. Category is the generic ``"object"`` (no semantics).
- ``OracleDetector``: for synthetic captures with ground truth. Each object visible in a frame is
  reported with detector-like noise on its 3D box (centre, size, yaw), a seeded miss rate, sometimes a
  confused category, and a seeded number of false positives placed on observed surfaces.

Both return ``Observation`` records. Imports numpy, ``gizmo_gym.pose`` / ``gizmo_gym.tasks.capture``
(back-projection) and the upstream helpers.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, Sequence, runtime_checkable

import numpy as np
from scipy import ndimage

from gizmo_gym.pose import PoseState, euler_zxy_matrix
from gizmo_gym.tasks.capture import backproject, box_of_mask
from upstream.capture import PosedCapture
from upstream.errors import CaptureError
from upstream.geometry import box_heights, cluster_points, gravity_box, support_heights, up_frame

__all__ = ["Observation", "Detector", "GeometricDetector", "GroundTruthObject", "OracleDetector", "box2d_of_mask"]


@dataclass(eq=False)
class Observation:
    """One detection in one frame.

    Attributes:
        frame: frame index in the capture.
        category: category name (``"object"`` when unknown).
        score: confidence in [0, 1].
        box2d: (4,) ``[x1, y1, x2, y2]`` pixels (x2, y2 exclusive).
        box3d: the detection's 3D box in world coordinates.
        mask: (H, W) bool pixels of the object, or None for a box-only detector.
        points: (M, 3) world points observed on the object in this frame (may be empty).
    """

    frame: int
    category: str
    score: float
    box2d: np.ndarray
    box3d: PoseState
    mask: np.ndarray | None = None
    points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))


@runtime_checkable
class Detector(Protocol):
    """Anything that reports the objects of one frame of a capture."""

    def detect(self, capture: PosedCapture, frame: int) -> list[Observation]:
        """Observations of frame ``frame`` (an index into ``capture``)."""
        ...


box2d_of_mask = box_of_mask
"""``[x1, y1, x2, y2]`` (x2, y2 exclusive) of a mask: ``gizmo_gym.tasks.capture.box_of_mask`` under its old name."""


@dataclass
class GeometricDetector:
    """Clusters above support planes, from depth alone (see the module docstring).

    Attributes:
        up: world up vector.
        plane_tol_m: points within this height of a support plane belong to it.
        voxel_m: clustering voxel (clusters closer than about one voxel merge).
        min_points: smallest cluster kept.
        min_size_m, max_size_m: kept clusters have largest extent in this range.
        contact_tol_m: a cluster rests on a plane when its lowest point is within this of the plane.
        stride: use every ``stride``-th pixel in each direction (speed).
    """

    up: Sequence[float] = (0.0, 0.0, 1.0)
    plane_tol_m: float = 0.015
    voxel_m: float = 0.02
    min_points: int = 40
    min_size_m: float = 0.03
    max_size_m: float = 0.6
    contact_tol_m: float = 0.04
    stride: int = 1

    def detect(self, capture: PosedCapture, frame: int) -> list[Observation]:
        depth = capture.depths[frame]
        h, w = depth.shape
        sub = np.zeros_like(depth)
        sub[:: self.stride, :: self.stride] = depth[:: self.stride, :: self.stride]
        pts, idx = backproject(sub, capture.intrinsics[frame], capture.poses[frame])
        if len(pts) < self.min_points:
            return []
        u = up_frame(self.up)
        q = pts @ u
        height = q[:, 2]
        planes = support_heights(pts, self.up, min_points=max(50, self.min_points))
        if not planes:
            return []
        # Each point above a plane, inside that plane's (hole-filled) footprint, belongs to the highest such
        # plane; points over no plane region (sides of furniture, walls below a top) belong to none.
        cell = 2 * self.voxel_m
        lo_xy = q[:, :2].min(0)
        cxy = np.floor((q[:, :2] - lo_xy) / cell).astype(np.int64)
        dims = cxy.max(0) + 1
        owner = np.full(len(pts), -1)
        for pi, ph in enumerate(planes):
            inl = np.abs(height - ph) <= self.plane_tol_m
            grid = np.zeros(tuple(dims), dtype=bool)
            grid[cxy[inl, 0], cxy[inl, 1]] = True
            grid = ndimage.binary_fill_holes(ndimage.binary_closing(grid, np.ones((5, 5), bool), iterations=2) | grid)
            above = (height > ph + self.plane_tol_m) & (height < ph + self.max_size_m) & grid[cxy[:, 0], cxy[:, 1]]
            owner[above] = pi  # planes ascend, so a higher plane overrides
        for ph in planes:
            owner[np.abs(height - ph) <= self.plane_tol_m] = -1
        out = []
        for pi, ph in enumerate(planes):
            sel_p = owner == pi
            pts_o, idx_o, h_o = pts[sel_p], idx[sel_p], height[sel_p]
            labels = cluster_points(pts_o, self.voxel_m, self.min_points)
            for lab in range(labels.max() + 1 if len(labels) else 0):
                sel = labels == lab
                cp = pts_o[sel]
                if h_o[sel].min() > ph + self.contact_tol_m + self.plane_tol_m:
                    continue  # floating: does not rest on the plane
                obs = self._observation(frame, cp, idx_o[sel], ph, u, depth)
                if obs is not None:
                    out.append(obs)
        return out

    def _observation(self, frame, cp, pix, floor_h, u, depth) -> Observation | None:
        h, w = depth.shape
        box = gravity_box(cp, self.up, quantile=0.01)
        # grow the box down to the plane it rests on (the contact band was removed with the plane)
        lo, _ = box_heights(box, self.up)
        if lo > floor_h:
            grow = lo - floor_h
            size = box.size.copy()
            size[2] += grow
            box = PoseState(center=box.center - u[:, 2] * grow / 2, rotation=box.rotation, size=size)
        if not self.min_size_m <= box.size.max() <= self.max_size_m:
            return None
        mask = np.zeros(h * w, dtype=bool)
        mask[pix] = True
        mask = mask.reshape(h, w)
        if self.stride > 1:  # fill the skipped pixels of the mask's neighbourhood
            mask = ndimage.binary_dilation(mask, np.ones((self.stride, self.stride), bool)) & (depth > 0)
        score = float(1.0 - np.exp(-len(cp) / (4.0 * self.min_points)))
        return Observation(frame=frame, category="object", score=score, box2d=box_of_mask(mask),
                           box3d=box, mask=mask, points=cp)


@dataclass(frozen=True)
class GroundTruthObject:
    """A ground-truth object of a synthetic capture: its category, true box and instance id."""

    category: str
    box: PoseState
    instance_id: int


@dataclass
class OracleDetector:
    """Ground truth with detector-like noise, misses and false positives (synthetic captures only).

    Attributes:
        objects: the ground-truth objects.
        instance_ids: (N, H, W) int per-frame instance-id images (-1 = no object).
        seed: base seed; frame ``f`` uses ``default_rng([seed, f])``, so results are reproducible.
        center_noise_rel: std of the centre error, relative to the box diagonal.
        size_noise_rel: std of the log size error per axis.
        yaw_noise_deg: std of the yaw error about ``up``.
        miss_rate: probability of missing a visible object in a frame.
        false_positives: mean number (Poisson) of spurious detections per frame.
        confusion_rate: probability that a detection reports another known category.
        min_pixels: an object needs this many visible pixels to be detectable.
        up: world up vector (yaw noise axis).
    """

    objects: Sequence[GroundTruthObject]
    instance_ids: np.ndarray
    seed: int = 0
    center_noise_rel: float = 0.08
    size_noise_rel: float = 0.1
    yaw_noise_deg: float = 8.0
    miss_rate: float = 0.15
    false_positives: float = 0.3
    confusion_rate: float = 0.05
    min_pixels: int = 30
    up: Sequence[float] = (0.0, 0.0, 1.0)

    def detect(self, capture: PosedCapture, frame: int) -> list[Observation]:
        if self.instance_ids.shape != capture.depths.shape:
            raise CaptureError(f"instance_ids {self.instance_ids.shape} do not match depths {capture.depths.shape}")
        rng = np.random.default_rng([self.seed, frame])
        ids = self.instance_ids[frame]
        depth = capture.depths[frame]
        k, c2w = capture.intrinsics[frame], capture.poses[frame]
        cats = sorted({o.category for o in self.objects})
        u = up_frame(self.up)
        out = []
        for obj in self.objects:
            mask = (ids == obj.instance_id) & (depth > 0)
            if mask.sum() < self.min_pixels or rng.random() < self.miss_rate:
                continue
            box = self._noisy(obj.box, rng, u)
            cat = obj.category
            if len(cats) > 1 and rng.random() < self.confusion_rate:
                cat = str(rng.choice([c for c in cats if c != cat]))
            pts, _ = backproject(depth, k, c2w, mask)
            score = float(np.clip(0.6 + 0.4 * min(1.0, mask.sum() / 2000.0) - 0.1 * rng.random(), 0, 1))
            out.append(Observation(frame, cat, score, box_of_mask(mask), box, mask, pts))
        for _ in range(rng.poisson(self.false_positives)):
            fp = self._false_positive(rng, depth, k, c2w, cats, u)
            if fp is not None:
                out.append(Observation(frame, *fp))
        return out

    def _noisy(self, box: PoseState, rng: np.random.Generator, u: np.ndarray) -> PoseState:
        yaw = rng.normal(0.0, self.yaw_noise_deg)
        r_up = u @ euler_zxy_matrix(yaw, 0.0, 0.0) @ u.T  # rotation about up
        center = box.center + rng.normal(0.0, self.center_noise_rel * box.diagonal / np.sqrt(3), 3)
        size = box.size * np.exp(rng.normal(0.0, self.size_noise_rel, 3))
        return PoseState(center=center, rotation=r_up @ box.rotation, size=size)

    def _false_positive(self, rng, depth, k, c2w, cats, u):
        h, w = depth.shape
        valid = np.flatnonzero(depth > 0)
        if len(valid) == 0:
            return None
        pix = rng.choice(valid)
        r, c = divmod(int(pix), w)
        half = int(rng.integers(6, 20))
        m = np.zeros((h, w), dtype=bool)
        m[max(0, r - half): r + half, max(0, c - half): c + half] = True
        m &= depth > 0
        pts, _ = backproject(depth, k, c2w, m)
        if len(pts) < 3:
            return None
        box = gravity_box(pts, u[:, 2], quantile=0.05)
        cat = str(rng.choice(cats)) if cats else "object"
        return cat, float(0.2 + 0.4 * rng.random()), box_of_mask(m), box, m, pts

"""Parse a posed RGB-D capture into a scene graph of evidence bundles (paper Sec. 2.2).

Pipeline (``parse_capture``):

1. keyframes: Eq. 1 (``upstream.keyframes.select_keyframes``) or uniform sampling (the ablation);
2. discovery: a ``Detector`` on every keyframe (``upstream.detectors``);
3. grouping (``group_observations``): observations of different keyframes join one candidate when their
   categories agree (if ``semantic``) and their 3D boxes agree (IoU >= ``group_iou`` or centres closer than
   ``group_center_rel`` of the mean box diagonal); union-find, so chains link;
4. representative box (``representative_box``): the medoid of the group's boxes under 3D IoU; its mean
   IoU to the others is the group's consistency;
5. full-sequence consolidation (``consolidate``): the box is projected into every frame; the frame's
   depth inside the projected region is tested against the box: points inside the (slightly grown) box
   are the object's observation, and rays that cross the (slightly shrunk) box but hit something behind it
   are free-space violations. A frame is kept when it has at least ``min_points`` inside and at most
   ``max_violation`` violating rays. A candidate with fewer than ``min_views`` kept frames is dropped (it is
   not supported by the capture's geometry). When the group was inconsistent, boxes fitted to the kept
   frames join the group's and the representative is re-selected; with ``refit`` the final box is the
   gravity-aligned box of the fused points instead;
6. relations and relation-aware refinement (``upstream.relations``).

Also re-exported here: ``Detector``, ``Observation``, the two detectors, ``EvidenceBundle``,
``SceneGraph`` and its file functions, so ``upstream.parse`` is the one entry point.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from gizmo_gym.metrics import box_iou_3d
from gizmo_gym.pose import PoseState, box_corners
from gizmo_gym.tasks.capture import voxel_downsample
from upstream.capture import PosedCapture
from upstream.detectors import Detector, GeometricDetector, GroundTruthObject, Observation, OracleDetector
from upstream.errors import CaptureError
from upstream.geometry import gravity_box, points_in_box, ray_box_depths, support_heights
from upstream.keyframes import (DEFAULT_DELTA_M, DEFAULT_LAMBDA, DEFAULT_TAU, DEFAULT_THRESHOLD, select_keyframes,
                                uniform_keyframes)
from upstream.relations import RelationConfig, infer_relations, refine_graph
from upstream.scene_graph import EvidenceBundle, Relation, SceneGraph, load_scene_graph, save_scene_graph

__all__ = [
    "Detector", "Observation", "GeometricDetector", "OracleDetector", "GroundTruthObject",
    "EvidenceBundle", "Relation", "SceneGraph", "save_scene_graph", "load_scene_graph",
    "ParseConfig", "FrameEvidence", "group_observations", "representative_box", "consolidate", "parse_capture",
]


@dataclass
class ParseConfig:
    """Settings of ``parse_capture`` (metres unless stated).

    Attributes:
        keyframes: ``"geometry"`` (Eq. 1) or ``"uniform"``.
        n_keyframes: keyframe count for ``"uniform"`` (None: as many as Eq. 1 would keep).
        delta, lam, tau, threshold: Eq. 1 parameters.
        semantic: grouping requires equal categories.
        group_iou, group_center_rel: 3D agreement for grouping.
        consistency_iou: a group whose representative has lower mean IoU to its members is inconsistent.
        consolidate: run full-sequence consolidation.
        margin_m: box growth for inside points / shrink for free-space rays.
        min_points, max_violation, min_views: frame validation and node survival.
        refit: replace the representative box by the box of the fused points.
        refine: run relation-aware refinement.
        up: world up vector.
        voxel_m: voxel of the fused partial points.
        relations: tolerances of relation inference/refinement.
    """

    keyframes: str = "geometry"
    n_keyframes: int | None = None
    delta: float = DEFAULT_DELTA_M
    lam: float = DEFAULT_LAMBDA
    tau: float = DEFAULT_TAU
    threshold: float = DEFAULT_THRESHOLD
    semantic: bool = True
    group_iou: float = 0.1
    group_center_rel: float = 0.5
    consistency_iou: float = 0.3
    consolidate: bool = True
    margin_m: float = 0.02
    min_points: int = 20
    max_violation: float = 0.25
    min_views: int = 2
    refit: bool = False
    refine: bool = True
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)
    voxel_m: float = 0.005
    relations: RelationConfig = field(default_factory=RelationConfig)


@dataclass
class FrameEvidence:
    """The consolidated observation of one object in one frame."""

    frame: int
    mask: np.ndarray
    box2d: np.ndarray
    points: np.ndarray
    n_inside: int
    violation: float


def group_observations(observations: Sequence[Observation], *, semantic: bool = True, min_iou: float = 0.1,
                       center_rel: float = 0.5) -> list[list[int]]:
    """Indices of observations grouped into object candidates (see the module docstring), largest first."""
    n = len(observations)
    parent = list(range(n))

    def find(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for i in range(n):
        for j in range(i + 1, n):
            a, b = observations[i], observations[j]
            if a.frame == b.frame or (semantic and a.category != b.category):
                continue
            diag = 0.5 * (a.box3d.diagonal + b.box3d.diagonal)
            near = np.linalg.norm(a.box3d.center - b.box3d.center) <= center_rel * diag
            if near or box_iou_3d(a.box3d, b.box3d) >= min_iou:
                parent[find(i)] = find(j)
    groups: dict[int, list[int]] = {}
    for i in range(n):
        groups.setdefault(find(i), []).append(i)
    return sorted(groups.values(), key=lambda g: (-len(g), g[0]))


def representative_box(boxes: Sequence[PoseState]) -> tuple[PoseState, float]:
    """The medoid under 3D IoU and its mean IoU to the other boxes (1.0 for a single box)."""
    if not boxes:
        raise CaptureError("representative_box needs at least one box")
    if len(boxes) == 1:
        return boxes[0], 1.0
    m = np.eye(len(boxes))
    for i in range(len(boxes)):
        for j in range(i + 1, len(boxes)):
            m[i, j] = m[j, i] = box_iou_3d(boxes[i], boxes[j])
    mean = (m.sum(1) - 1.0) / (len(boxes) - 1)
    k = int(np.argmax(mean))
    return boxes[k], float(mean[k])


def consolidate(capture: PosedCapture, box: PoseState, *, margin_m: float = 0.02, min_points: int = 20,
                max_violation: float = 0.25, delta: float = DEFAULT_DELTA_M, frames: Sequence[int] | None = None
                ) -> list[FrameEvidence]:
    """Project ``box`` into the frames and keep those whose depth agrees with it (module docstring, step 5)."""
    out = []
    corners = box_corners(box)
    grown = PoseState(box.center, box.rotation, box.size + 2 * margin_m)
    shrunk = PoseState(box.center, box.rotation, np.maximum(box.size - 2 * margin_m, 1e-3))
    for f in range(len(capture)) if frames is None else frames:
        k, c2w, depth = capture.intrinsics[f], capture.poses[f], capture.depths[f]
        h, w = depth.shape
        w2c = np.linalg.inv(c2w)
        cam = corners @ w2c[:3, :3].T + w2c[:3, 3]
        if (cam[:, 2] <= 1e-3).any():
            continue  # box (partly) behind the camera
        uv = (cam @ k.T)[:, :2] / cam[:, 2:3]
        c0, r0 = np.floor(uv.min(0) + 0.5).astype(int)
        c1, r1 = np.floor(uv.max(0) + 0.5).astype(int) + 1
        c0, r0, c1, r1 = max(c0, 0), max(r0, 0), min(c1, w), min(r1, h)
        if c1 <= c0 or r1 <= r0:
            continue
        block = depth[r0:r1, c0:c1]
        rows, cols = np.nonzero(block > 0)
        if len(rows) < min_points:
            continue
        z = block[rows, cols].astype(np.float64)
        pix = np.stack([cols + c0, rows + r0, np.ones_like(cols)], 1).astype(np.float64)
        rays_cam = pix @ np.linalg.inv(k).T  # z-component 1: ray parameter = z-depth
        rays = rays_cam @ c2w[:3, :3].T
        pts = c2w[:3, 3] + rays * z[:, None]
        inside = points_in_box(pts, grown)
        n_in = int(inside.sum())
        if n_in < min_points:
            continue
        t0, t1 = ray_box_depths(c2w[:3, 3], rays, shrunk)
        crosses = (t1 > t0) & (t1 > 0)
        through = crosses & (z > t1 + delta)
        violation = float(through.sum() / max(crosses.sum(), 1))
        if violation > max_violation:
            continue
        mask = np.zeros((h, w), dtype=bool)
        mask[rows[inside] + r0, cols[inside] + c0] = True
        rr, cc = rows[inside] + r0, cols[inside] + c0
        out.append(FrameEvidence(f, mask, np.array([cc.min(), rr.min(), cc.max() + 1, rr.max() + 1], float),
                                 pts[inside], n_in, violation))
    return out


def _fuse(points: list[np.ndarray], voxel_m: float) -> np.ndarray:
    pts = np.concatenate([p.reshape(-1, 3) for p in points]) if points else np.zeros((0, 3))
    if len(pts) == 0:
        return pts.astype(np.float32)
    p, _ = voxel_downsample(pts.astype(np.float64), np.zeros((len(pts), 3), np.uint8), voxel_m)
    return p


def _pick_keyframes(capture: PosedCapture, cfg: ParseConfig) -> list[int]:
    if cfg.keyframes == "geometry":
        return select_keyframes(capture.depths, capture.intrinsics, capture.poses, delta=cfg.delta, lam=cfg.lam,
                                tau=cfg.tau, threshold=cfg.threshold)
    if cfg.keyframes == "uniform":
        k = cfg.n_keyframes
        if k is None:
            k = len(select_keyframes(capture.depths, capture.intrinsics, capture.poses, delta=cfg.delta, lam=cfg.lam,
                                     tau=cfg.tau, threshold=cfg.threshold))
        return uniform_keyframes(len(capture), min(int(k), len(capture)))
    raise CaptureError(f"keyframes must be 'geometry' or 'uniform', got {cfg.keyframes!r}")


def floor_height(capture: PosedCapture, up=(0.0, 0.0, 1.0), frames: Sequence[int] | None = None) -> float | None:
    """Height of the lowest support plane seen in ``frames`` (all when None), or None."""
    frames = range(len(capture)) if frames is None else frames
    from gizmo_gym.tasks.capture import backproject

    pts = [backproject(capture.depths[f][::4, ::4], capture.intrinsics[f] * [[0.25], [0.25], [1]],
                       capture.poses[f])[0] for f in frames]
    planes = support_heights(np.concatenate(pts), up) if pts else []
    return planes[0] if planes else None


def parse_capture(capture: PosedCapture, detector: Detector, config: ParseConfig | None = None, *,
                  keyframes: Sequence[int] | None = None) -> SceneGraph:
    """Run the parse pipeline of the module docstring; returns the scene graph.

    Args:
        capture: the posed RGB-D sequence.
        detector: any ``Detector``.
        config: settings (defaults: ``ParseConfig()``).
        keyframes: explicit keyframes (overrides ``config.keyframes``).
    """
    cfg = config or ParseConfig()
    keys = list(keyframes) if keyframes is not None else _pick_keyframes(capture, cfg)
    obs = [o for f in keys for o in detector.detect(capture, f)]
    nodes: list[EvidenceBundle] = []
    for gi, group in enumerate(group_observations(obs, semantic=cfg.semantic, min_iou=cfg.group_iou,
                                                  center_rel=cfg.group_center_rel)):
        members = [obs[i] for i in group]
        boxes = [m.box3d for m in members]
        rep, consistency = representative_box(boxes)
        cats, counts = np.unique([m.category for m in members], return_counts=True)
        cue = str(cats[np.argmax(counts)])
        score = float(1.0 - np.prod([1.0 - min(max(m.score, 0.0), 0.999) for m in members]))
        if cfg.consolidate:
            ev = consolidate(capture, rep, margin_m=cfg.margin_m, min_points=cfg.min_points,
                             max_violation=cfg.max_violation, delta=cfg.delta)
            if len(ev) < cfg.min_views:
                continue
            if consistency < cfg.consistency_iou:
                extra = [gravity_box(e.points, cfg.up, quantile=0.01) for e in ev if len(e.points) >= 10]
                rep, consistency = representative_box(boxes + extra)
            views = [e.frame for e in ev]
            masks = [e.mask for e in ev]
            boxes2d = np.stack([e.box2d for e in ev])
            pts = _fuse([e.points for e in ev], cfg.voxel_m)
        else:
            views = [m.frame for m in members]
            masks = [m.mask if m.mask is not None else np.zeros(capture.depths.shape[1:], bool) for m in members]
            boxes2d = np.stack([m.box2d for m in members])
            pts = _fuse([m.points for m in members], cfg.voxel_m)
            order = np.argsort(views, kind="stable")
            views, masks, boxes2d = [views[k] for k in order], [masks[k] for k in order], boxes2d[order]
        box = gravity_box(pts, cfg.up, quantile=0.01) if cfg.refit and len(pts) >= 10 else rep
        nodes.append(EvidenceBundle(views=views, masks=masks, boxes2d=boxes2d, points=pts, box=box, cue=cue,
                                    score=score, node_id=gi))
    graph = SceneGraph(nodes=nodes, edges=[], capture_name=capture.name, up=np.asarray(cfg.up, float))
    if cfg.refine:
        graph = refine_graph(graph, capture, floor_height=floor_height(capture, cfg.up, keys), config=cfg.relations)
    else:
        graph.edges = infer_relations(graph.nodes, cfg.up, cfg.relations)
    return graph

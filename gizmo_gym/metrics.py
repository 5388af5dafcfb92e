"""Pose, box and scene metrics of the paper (Sec. 3), as pure numpy/scipy functions.

Units: distances in metres, angles in degrees, IoU / GIoU / F-Score / AP unitless. A box is a
``PoseState`` or a ``(center, rotation, size)`` tuple (its oriented 3D box). Point sets are (N, 3).

- ``box_iou_3d``: exact IoU of two oriented boxes. The intersection polytope is built by clipping one
  box's faces against the other's six half-spaces (Sutherland–Hodgman per face plus a cap polygon per
  clipping plane); its volume is summed from tetrahedra. No sampling, no qhull, never above 1.
- ``box_giou_3d``: ``IoU − (vol(C) − vol(A ∪ B)) / vol(C)`` with ``C`` the convex hull of the 16 corners.
- ``add_sb``: ½ (mean NN distance pred→gt + mean NN distance gt→pred), KD-trees.
- ``diameter``: max pairwise distance (on convex-hull vertices).
- ``rotation_error_deg``: geodesic angle, minimised over an optional symmetry.
- ``chamfer_squared``: mean squared NN distance both ways, summed. ``f_score``: at a distance threshold.
- ``aabb_iou``: axis-aligned box IoU. ``average_precision_3d``: class-agnostic AP over 3D-IoU thresholds.

This module imports only numpy, scipy and ``gizmo_gym.pose``.
"""

from __future__ import annotations

from typing import Iterable, Sequence

import numpy as np
from scipy.spatial import ConvexHull, QhullError, cKDTree

from gizmo_gym.pose import as_pose, axis_angle_matrix, box_corners

__all__ = [
    "box_iou_3d",
    "box_giou_3d",
    "box_overlap_3d",
    "box_volume",
    "add_sb",
    "add_sb_success",
    "diameter",
    "rotation_error_deg",
    "box_symmetries",
    "translation_error_rel",
    "log_scale_error",
    "chamfer_squared",
    "f_score",
    "aabb_iou",
    "aabb_of",
    "average_precision_3d",
    "AP_IOU_THRESHOLDS",
]

#: IoU thresholds of the detection AP, 0.05:0.05:0.50, rounded so that 0.15 is 0.15 (not 0.15000000000000002).
AP_IOU_THRESHOLDS = tuple(float(t) for t in np.round(np.arange(1, 11) * 0.05, 2))

# Box faces as corner indices (corner order of pose.box_corners: index bits are (x, y, z) signs).
_FACES = (
    (0, 1, 3, 2),  # -x
    (4, 6, 7, 5),  # +x
    (0, 4, 5, 1),  # -y
    (2, 3, 7, 6),  # +y
    (0, 2, 6, 4),  # -z
    (1, 5, 7, 3),  # +z
)


def box_volume(box) -> float:
    """Volume of an oriented box, m³."""
    return float(np.prod(as_pose(box).size))


def _halfspaces(box) -> tuple[np.ndarray, np.ndarray]:
    """Outward normals (6, 3) and offsets (6,) with the box = {x : n·x <= d}."""
    st = as_pose(box)
    n = np.concatenate([st.rotation.T, -st.rotation.T])  # +x, +y, +z, -x, -y, -z (rows)
    half = np.concatenate([st.size, st.size]) / 2.0
    d = n @ st.center + half
    return n, d


def _clip(faces: list[np.ndarray], n: np.ndarray, d: float, eps: float) -> list[np.ndarray]:
    """Clip a closed convex polyhedron (list of planar convex polygons) by the half-space n·x <= d."""
    out_faces: list[np.ndarray] = []
    cap: list[np.ndarray] = []
    signed = [poly @ n - d for poly in faces]
    if any((np.abs(s) <= eps).all() for s in signed):
        # A face lies on the plane: it is a supporting plane, nothing is cut and no cap is needed
        # (adding one would count that face twice).
        return [poly for poly, s in zip(faces, signed) if (s <= eps).all()]
    for poly, s in zip(faces, signed):
        if (s <= eps).all():
            out_faces.append(poly)
            cap.extend(poly[np.abs(s) <= eps])
            continue
        if (s >= -eps).all():
            cap.extend(poly[np.abs(s) <= eps])
            continue
        kept = []
        k = len(poly)
        for i in range(k):
            p, q, sp, sq = poly[i], poly[(i + 1) % k], s[i], s[(i + 1) % k]
            if sp <= eps:
                kept.append(p)
                if abs(sp) <= eps:
                    cap.append(p)
            if (sp < -eps and sq > eps) or (sp > eps and sq < -eps):
                x = p + (q - p) * (sp / (sp - sq))
                kept.append(x)
                cap.append(x)
        if len(kept) >= 3:
            out_faces.append(np.asarray(kept))
    if len(cap) >= 3:
        pts = np.asarray(cap)
        c = pts.mean(axis=0)
        u = pts - c
        # an in-plane basis: any vector not parallel to n
        a = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
        a /= np.linalg.norm(a)
        b = np.cross(n, a)
        order = np.argsort(np.arctan2(u @ b, u @ a))
        out_faces.append(pts[order])
    return out_faces


def _polyhedron_volume(faces: list[np.ndarray]) -> float:
    if len(faces) < 4:
        return 0.0
    o = np.concatenate(faces).mean(axis=0)
    vol = 0.0
    for poly in faces:
        a = poly[0] - o
        b = poly[1:-1] - o
        c = poly[2:] - o
        vol += float(np.abs(np.einsum("j,ij->i", a, np.cross(b, c))).sum())
    return vol / 6.0


def _intersection_volume(a, b) -> float:
    sa, sb = as_pose(a), as_pose(b)
    # Quick rejection: the bounding spheres do not meet.
    if np.linalg.norm(sa.center - sb.center) > 0.5 * (sa.diagonal + sb.diagonal):
        return 0.0
    corners = box_corners(sa)
    faces = [corners[list(f)] for f in _FACES]
    n, d = _halfspaces(sb)
    eps = 1e-12 * max(1.0, float(np.abs(corners).max()))
    for i in range(6):
        faces = _clip(faces, n[i], d[i], eps)
        if not faces:
            return 0.0
    return _polyhedron_volume(faces)


def box_iou_3d(a, b) -> float:
    """Exact IoU of two oriented 3D boxes, in [0, 1].

    Example:
        >>> box = (np.zeros(3), np.eye(3), np.ones(3))
        >>> shifted = (np.array([0.5, 0, 0]), np.eye(3), np.ones(3))
        >>> round(box_iou_3d(box, shifted), 6)  # overlap 0.5, union 1.5
        0.333333
    """
    inter = _intersection_volume(a, b)
    union = box_volume(a) + box_volume(b) - inter
    return float(min(max(inter / union, 0.0), 1.0)) if union > 0 else 0.0


def box_overlap_3d(a, b) -> tuple[float, float]:
    """``(IoU, GIoU)`` of two oriented boxes, sharing one intersection computation."""
    inter = _intersection_volume(a, b)
    union = box_volume(a) + box_volume(b) - inter
    iou = min(max(inter / union, 0.0), 1.0)
    hull = ConvexHull(np.concatenate([box_corners(a), box_corners(b)])).volume
    hull = max(hull, union)  # the hull contains the union; guard against round-off
    return float(iou), float(iou - (hull - union) / hull)


def box_giou_3d(a, b) -> float:
    """Generalised IoU of oriented boxes, in (-1, 1]; enclosure = convex hull of the 16 corners."""
    return box_overlap_3d(a, b)[1]


def add_sb(points_pred: np.ndarray, points_gt: np.ndarray, *, tree_pred: cKDTree | None = None, tree_gt: cKDTree | None = None) -> float:
    """Symmetric bidirectional ADD (ADD-SB), metres: ½ (mean NN pred→gt + mean NN gt→pred).

    Prebuilt ``cKDTree`` objects of either set may be passed to skip their construction.
    """
    p = np.asarray(points_pred, dtype=np.float64)
    g = np.asarray(points_gt, dtype=np.float64)
    tg = tree_gt if tree_gt is not None else cKDTree(g)
    tp = tree_pred if tree_pred is not None else cKDTree(p)
    d_pg, _ = tg.query(p, k=1)
    d_gp, _ = tp.query(g, k=1)
    return float(0.5 * (d_pg.mean() + d_gp.mean()))


def add_sb_success(add_sb_m, diameter_m, k: float) -> np.ndarray | bool:
    """ADD-SB@k: ``add_sb < k · diameter`` (elementwise for arrays)."""
    out = np.asarray(add_sb_m) < k * np.asarray(diameter_m)
    return bool(out) if out.ndim == 0 else out


def diameter(points: np.ndarray) -> float:
    """Maximum pairwise distance of a point set, metres (exact; computed on convex-hull vertices)."""
    p = np.unique(np.asarray(points, dtype=np.float64), axis=0)
    if len(p) < 2:
        return 0.0
    try:
        p = p[ConvexHull(p).vertices]
    except (QhullError, ValueError):  # flat or degenerate set: fall back to all points
        pass
    best = 0.0
    for i in range(0, len(p), 2048):  # chunked brute force over the (few) hull vertices
        d2 = ((p[i : i + 2048, None, :] - p[None, :, :]) ** 2).sum(-1)
        best = max(best, float(d2.max()))
    return float(np.sqrt(best))


def _angle_of(m: np.ndarray) -> np.ndarray:
    """Rotation angle (degrees) of rotation matrices (..., 3, 3); accurate near 0 and near 180°."""
    tr = np.trace(m, axis1=-2, axis2=-1)
    w = np.stack([m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]], -1)
    s = np.linalg.norm(w, axis=-1)
    ang = np.arctan2(s, tr - 1.0)
    return np.degrees(ang)


def box_symmetries(symmetry: dict | None, size: np.ndarray, rtol: float = 0.01) -> list[np.ndarray]:
    """The elements of ``symmetry`` (local frame) that also map the object's 3D box onto itself.

    The reward scores the box (GIoU) as well as the rotation, so a symmetry-equivalent pose only counts
    when its box is the target's box: a signed axis permutation that swaps only (nearly) equal extents.
    A continuous axis contributes its spins by 180° (and by 90° when the two extents across it are equal).
    The identity is always included.
    """
    out = [np.eye(3)]
    if not symmetry:
        return out
    s = np.asarray(size, float)

    def keeps_box(r: np.ndarray) -> bool:
        a = np.abs(np.round(r))
        if not np.allclose(np.abs(r), a, atol=1e-6) or not np.allclose(a.sum(0), 1) or not np.allclose(a.sum(1), 1):
            return False
        return bool(np.allclose(a @ s, s, rtol=rtol))

    cands = [np.asarray(r, float) for r in symmetry.get("rotations", [])]
    if symmetry.get("type") == "continuous":
        axis = np.asarray(symmetry["axis"], float)
        axis = axis / np.linalg.norm(axis)
        spins = [axis_angle_matrix(axis, np.deg2rad(d)) for d in (90.0, 180.0, 270.0)]
        cands = spins + [sp @ c for sp in [np.eye(3)] + spins for c in cands] + cands
    for c in cands:
        if keeps_box(c) and not any(np.allclose(c, o, atol=1e-6) for o in out):
            out.append(np.round(c))
    return out


def rotation_error_deg(rot_pred, rot_gt, symmetry: dict | None = None) -> float | np.ndarray:
    """Geodesic angle between rotations, degrees, in [0, 180]; batched over leading dims.

    ``symmetry`` (in the object's local frame) takes the minimum over equivalent ground truths:
    ``{"type": "discrete", "rotations": [R_1, ...]}`` (the identity is always included) or
    ``{"type": "continuous", "axis": [ax, ay, az]}`` (any rotation about that local axis; an optional
    ``"rotations"`` list adds discrete elements, e.g. a flip of a can). For a continuous axis ``a`` the
    minimum has the closed form ``angle(R_pred a, R_gt a)``.
    """
    rp = np.asarray(rot_pred, dtype=np.float64)
    rg = np.asarray(rot_gt, dtype=np.float64)
    syms = [np.eye(3)]
    kind = None
    if symmetry:
        kind = symmetry.get("type")
        if kind not in ("discrete", "continuous"):
            raise ValueError(f"symmetry type must be 'discrete' or 'continuous', got {kind!r}")
        syms += [np.asarray(r, dtype=np.float64) for r in symmetry.get("rotations", [])]
    errs = []
    for s in syms:
        g = rg @ s
        if kind == "continuous":
            a = np.asarray(symmetry["axis"], dtype=np.float64)
            a = a / np.linalg.norm(a)
            u, v = rp @ a, g @ a
            cos = np.clip((u * v).sum(-1), -1.0, 1.0)
            sin = np.linalg.norm(np.cross(u, v), axis=-1)
            errs.append(np.degrees(np.arctan2(sin, cos)))
        else:
            errs.append(_angle_of(np.swapaxes(rp, -1, -2) @ g))
    out = np.min(np.stack(errs), axis=0)
    return float(out) if np.ndim(out) == 0 else out


def translation_error_rel(center_pred, center_gt, size_gt) -> float:
    """Centre distance over the target box diagonal (unitless)."""
    return float(np.linalg.norm(np.asarray(center_pred, float) - np.asarray(center_gt, float)) / np.linalg.norm(size_gt))


def log_scale_error(size_pred, size_gt) -> float:
    """Largest per-axis ``|log(s_i / s*_i)|`` (unitless; 0.01 ≈ 1 % off on the worst axis)."""
    return float(np.abs(np.log(np.asarray(size_pred, float) / np.asarray(size_gt, float))).max())


def _nn(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    d_ab, _ = cKDTree(b).query(a, k=1)
    d_ba, _ = cKDTree(a).query(b, k=1)
    return d_ab, d_ba


def chamfer_squared(a: np.ndarray, b: np.ndarray) -> float:
    """Chamfer distance with squared distances, m²: mean_a min_b |a−b|² + mean_b min_a |a−b|²."""
    d_ab, d_ba = _nn(a, b)
    return float((d_ab**2).mean() + (d_ba**2).mean())


def f_score(pred: np.ndarray, gt: np.ndarray, threshold: float) -> float:
    """F-Score at a distance threshold (m): harmonic mean of precision (pred within ``threshold`` of gt)
    and recall (gt within ``threshold`` of pred); 0 when both are 0."""
    d_pg, d_gp = _nn(pred, gt)
    p = float((d_pg <= threshold).mean())
    r = float((d_gp <= threshold).mean())
    return 0.0 if p + r == 0 else 2 * p * r / (p + r)


def aabb_of(points: np.ndarray) -> np.ndarray:
    """Axis-aligned box (2, 3) = [min; max] of a point set."""
    p = np.asarray(points, dtype=np.float64)
    return np.stack([p.min(axis=0), p.max(axis=0)])


def aabb_iou(box_a, box_b) -> float:
    """IoU of axis-aligned boxes given as (2, 3) [min; max] arrays."""
    a = np.asarray(box_a, dtype=np.float64)
    b = np.asarray(box_b, dtype=np.float64)
    inter = np.prod(np.clip(np.minimum(a[1], b[1]) - np.maximum(a[0], b[0]), 0.0, None))
    union = np.prod(a[1] - a[0]) + np.prod(b[1] - b[0]) - inter
    return float(inter / union) if union > 0 else 0.0


def _ap_at(iou: np.ndarray, order: np.ndarray, n_gt: int, thr: float) -> float:
    """VOC-style all-point interpolated AP of score-ranked predictions at one IoU threshold."""
    if n_gt == 0:
        return float("nan")
    if iou.shape[0] == 0:
        return 0.0
    matched = np.zeros(n_gt, dtype=bool)
    tp = np.zeros(len(order))
    for rank, i in enumerate(order):
        cand = np.where(~matched & (iou[i] >= thr))[0]
        if len(cand):
            j = cand[np.argmax(iou[i, cand])]
            matched[j] = True
            tp[rank] = 1.0
    ctp = np.cumsum(tp)
    recall = ctp / n_gt
    precision = ctp / np.arange(1, len(order) + 1)
    # precision envelope, then area under the step curve
    mrec = np.concatenate([[0.0], recall, [1.0]])
    mpre = np.concatenate([[0.0], precision, [0.0]])
    mpre = np.maximum.accumulate(mpre[::-1])[::-1]
    idx = np.where(mrec[1:] != mrec[:-1])[0]
    return float(((mrec[idx + 1] - mrec[idx]) * mpre[idx + 1]).sum())


def average_precision_3d(
    pred_boxes: Sequence,
    pred_scores: Iterable[float],
    gt_boxes: Sequence,
    thresholds: Sequence[float] = AP_IOU_THRESHOLDS,
) -> dict:
    """Class-agnostic AP of one scene over 3D-IoU thresholds (oriented boxes).

    Predictions are ranked by score; each is greedily matched to the unmatched ground truth of highest
    IoU at or above the threshold. Returns ``{"map": mean over thresholds, "ap": {thr: AP}}``; with no
    ground truth the scene's AP is NaN (skip it when averaging over scenes).
    """
    scores = np.asarray(list(pred_scores), dtype=np.float64)
    if len(scores) != len(pred_boxes):
        raise ValueError(f"{len(pred_boxes)} boxes but {len(scores)} scores")
    iou = np.array([[box_iou_3d(p, g) for g in gt_boxes] for p in pred_boxes]).reshape(len(pred_boxes), len(gt_boxes))
    order = np.argsort(-scores, kind="stable")
    ths = [float(np.round(t, 2)) for t in thresholds]
    ap = {t: _ap_at(iou, order, len(gt_boxes), t) for t in ths}
    return {"map": float(np.mean(list(ap.values()))), "ap": ap}

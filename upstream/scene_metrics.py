"""Scene-level metrics of the paper (Sec. 3.1, 3.3) as thin wrappers over ``gizmo_gym.metrics``.

- ``detection_metrics``: class-agnostic AP of one scene at 3D IoU 0.05:0.05:0.50 (``map``), plus AP@25 and
  AP@50 (from the same computation).
- ``scene_reconstruction_metrics``: scene Chamfer with squared distances, both directions summed
  (``chamfer_squared``), and scene F-Score at 0.1 m, on surface samples of the composed and the true scene.
- ``match_objects``: one-to-one matching of predicted and true objects by 3D IoU (Hungarian).
- ``bbox_iou``: mean axis-aligned box IoU over matched pairs (unmatched true objects count 0).
- ``object_metrics``: per matched pair, both point sets are normalised by the true object's box
  (centre and diagonal; each set centred on its own box centre), then CD and F-Score at ``object_fscore_m``
  (in normalised units); averaged over pairs. No extra rigid alignment is run (documented difference).

No metric is re-implemented here.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import linear_sum_assignment

from gizmo_gym.metrics import aabb_iou, aabb_of, average_precision_3d, box_iou_3d, chamfer_squared, f_score

__all__ = ["detection_metrics", "scene_reconstruction_metrics", "match_objects", "bbox_iou", "object_metrics",
           "SCENE_FSCORE_M"]

SCENE_FSCORE_M = 0.1  #: scene F-Score threshold (paper: 0.1 m).


def detection_metrics(pred_boxes, scores, gt_boxes) -> dict:
    """``{"map", "ap25", "ap50"}`` of one scene (NaN when the scene has no ground truth)."""
    res = average_precision_3d(list(pred_boxes), list(scores), list(gt_boxes))
    return {"map": res["map"], "ap25": res["ap"][0.25], "ap50": res["ap"][0.5]}


def scene_reconstruction_metrics(pred_points: np.ndarray, gt_points: np.ndarray, threshold_m: float = SCENE_FSCORE_M) -> dict:
    """``{"cd_m2", "fscore"}`` of two scene surface samples."""
    return {"cd_m2": chamfer_squared(pred_points, gt_points), "fscore": f_score(pred_points, gt_points, threshold_m)}


def match_objects(pred_boxes, gt_boxes, min_iou: float = 0.0) -> list[tuple[int, int]]:
    """Hungarian matching maximising 3D IoU; pairs with IoU <= ``min_iou`` are dropped."""
    if not len(pred_boxes) or not len(gt_boxes):
        return []
    iou = np.array([[box_iou_3d(p, g) for g in gt_boxes] for p in pred_boxes])
    rows, cols = linear_sum_assignment(-iou)
    return [(int(r), int(c)) for r, c in zip(rows, cols) if iou[r, c] > min_iou]


def bbox_iou(pred_points: list[np.ndarray], gt_points: list[np.ndarray], pairs: list[tuple[int, int]]) -> float:
    """Mean axis-aligned box IoU of matched objects over all true objects (unmatched = 0)."""
    if not gt_points:
        return float("nan")
    total = sum(aabb_iou(aabb_of(pred_points[i]), aabb_of(gt_points[j])) for i, j in pairs)
    return float(total / len(gt_points))


def object_metrics(pred_points: list[np.ndarray], gt_points: list[np.ndarray], pairs: list[tuple[int, int]],
                   object_fscore_m: float = 0.05) -> dict:
    """Mean normalised object CD and F-Score over matched pairs (NaN without pairs)."""
    cds, fs = [], []
    for i, j in pairs:
        g = np.asarray(gt_points[j], float)
        p = np.asarray(pred_points[i], float)
        gb, pb = aabb_of(g), aabb_of(p)
        scale = float(np.linalg.norm(gb[1] - gb[0])) or 1.0
        gn = (g - gb.mean(0)) / scale
        pn = (p - pb.mean(0)) / scale
        cds.append(chamfer_squared(pn, gn))
        fs.append(f_score(pn, gn, object_fscore_m))
    if not pairs:
        return {"object_cd": float("nan"), "object_fscore": float("nan")}
    return {"object_cd": float(np.mean(cds)), "object_fscore": float(np.mean(fs))}

"""Per-task scoring: every continuous metric of a pose against a task's hidden target, in one place.

``TaskScorer(task).evaluate(state)`` is what the env reports in ``info["metrics"]`` each step, and what
evaluation, benchmarks and the expert's checks call when they score poses without rendering. The asset
surface samples are drawn once per task (seeded by the task id), the target-side KD-trees once per target.
"""

from __future__ import annotations

import zlib

import numpy as np
from scipy.spatial import cKDTree

from gizmo_gym import metrics as M
from gizmo_gym.pose import PoseState, transform_points

__all__ = ["TaskScorer", "METRIC_KEYS"]

#: The keys of ``TaskScorer.evaluate`` (= ``info["metrics"]``).
METRIC_KEYS = ("rotation_error_deg", "translation_error_rel", "log_scale_error", "iou_3d", "giou_3d", "add_sb_m", "add_sb_rel", "add_sb_true_m")


def _stable_seed(text: str) -> int:
    return zlib.crc32(text.encode()) & 0xFFFFFFFF


class TaskScorer:
    """Scores poses of one task's asset against its target ``x*``.

    Args:
        task: a ``gizmo_gym.tasks.Task`` (uses its asset mesh, target, symmetry and true-object points).
        asset_points: surface samples of the asset for ADD-SB.

    Metrics (units): ``rotation_error_deg`` (symmetry-aware geodesic angle), ``translation_error_rel``
    (centre distance / target box diagonal), ``log_scale_error`` (worst-axis ``|log(s/s*)|``), ``iou_3d``,
    ``giou_3d`` (oriented boxes, exact), ``add_sb_m`` (asset at the pose vs the same asset at the target,
    or at its nearest symmetric copy with the same box for a symmetric object, m),
    ``add_sb_rel`` (that over the target asset's diameter), ``add_sb_true_m`` (asset at the pose vs the
    TRUE object's surface samples, m; non-zero at ``x*`` when the asset is mismatched).
    """

    def __init__(self, task, asset_points: int = 2048):
        from gizmo_gym.tasks.meshes import sample_surface

        self.task = task
        rng = np.random.default_rng(_stable_seed(task.task_id))
        self.asset_samples = sample_surface(task.asset_vertices, task.asset_faces, int(asset_points), rng)
        self.true_points = np.asarray(task.object_points, dtype=np.float64)
        self.true_tree = cKDTree(self.true_points)
        self.target_points = transform_points(task.target, self.asset_samples)
        self.target_tree = cKDTree(self.target_points)
        self.target_diameter = M.diameter(self.target_points)
        # Symmetric objects: the target's symmetric copies with the same box are equally correct answers
        # (the rotation error takes its minimum over the symmetry too); a mismatched asset is not exactly
        # symmetric itself, so ADD-SB takes its minimum over those copies.
        tgt = task.target
        self._copies = [(self.target_points, self.target_tree)]
        for s in M.box_symmetries(task.symmetry, tgt.size)[1:]:
            pts = transform_points(PoseState(center=tgt.center, rotation=tgt.rotation @ s, size=tgt.size), self.asset_samples)
            self._copies.append((pts, cKDTree(pts)))

    def evaluate(self, state: PoseState) -> dict[str, float]:
        """Every metric of ``state`` against the target (plain Python floats)."""
        tgt = self.task.target
        iou, giou = M.box_overlap_3d(state, tgt)
        pts = transform_points(state, self.asset_samples)
        tree = cKDTree(pts)
        add = min(M.add_sb(pts, p, tree_pred=tree, tree_gt=t) for p, t in self._copies)
        return {
            "rotation_error_deg": float(M.rotation_error_deg(state.rotation, tgt.rotation, self.task.symmetry)),
            "translation_error_rel": M.translation_error_rel(state.center, tgt.center, tgt.size),
            "log_scale_error": M.log_scale_error(state.size, tgt.size),
            "iou_3d": iou,
            "giou_3d": giou,
            "add_sb_m": add,
            "add_sb_rel": add / self.target_diameter,
            "add_sb_true_m": M.add_sb(pts, self.true_points, tree_pred=tree, tree_gt=self.true_tree),
        }

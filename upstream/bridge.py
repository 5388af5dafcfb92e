"""The bridge from an ``EvidenceBundle`` (a scene-graph node) to a GizmoAct task (paper Sec. 2.3, 2.4).

``bundle_to_task`` builds a ``gizmo_gym.tasks.Task`` from one node:

- frames: the bundle's views (colour, depth, intrinsics, pose of the capture) with the node's per-view mask
  and 2D box; the views with the largest masks first, at most ``max_frames`` (``frames[0]`` is the main view);
- scene cloud: the capture's fused points and colours;
- asset: the generated mesh (``upstream.generate``), already in the canonical unit box;
- initial pose ``x0``: the representative box (``upstream.generate.placement_pose``), as in the paper;
- target ``x*``: the matched ground-truth object's box when the capture is synthetic, written in the one of
  its 24 equivalent axis labellings (``equivalent_box_nearest``) whose rotation is nearest to ``x0``: the
  generated asset lives in the frame of the representative box, so this is the box the asset must reach
  without relabelling its axes. Without ground truth (real captures, or a node that matches no true
  object) the target is ``x0`` itself and the task is marked ``provenance["scored"] = False``;
- ``object_points``: surface samples of the true object when known, else the node's fused partial points.

``capture_rgb`` gives the colour images (a depth shading when the capture has no colour). Imports numpy,
trimesh, ``gizmo_gym`` (pose, metrics, tasks) and the upstream modules; never the env.
"""

from __future__ import annotations

import numpy as np
import trimesh

from gizmo_gym.metrics import rotation_error_deg
from gizmo_gym.pose import AXIS_PERMUTATIONS, PoseState, orthonormalize, permutation_matrix
from gizmo_gym.tasks.format import Frame, Task
from upstream.capture import PosedCapture
from upstream.errors import CaptureError
from upstream.generate import placement_pose
from upstream.scene_graph import EvidenceBundle

__all__ = ["equivalent_box_nearest", "capture_rgb", "bundle_frames", "bundle_to_task", "BRIDGE_INITIALIZER"]

#: ``Task.initializer`` of a bridged task: x0 is the parse stage's representative box.
BRIDGE_INITIALIZER = "upstream-box"


def equivalent_box_nearest(box: PoseState, rotation: np.ndarray) -> PoseState:
    """The same oriented box as ``box`` with its axes relabelled so that its rotation is nearest to ``rotation``.

    A box ``(p, R, s)`` equals ``(p, R M, |M|^T s)`` for each of the 24 signed axis permutations ``M``
    (``gizmo_gym.pose.AXIS_PERMUTATIONS``); the one with the smallest geodesic distance to ``rotation`` wins
    (first in ``AXIS_PERMUTATIONS`` order on ties).
    """
    rot = np.asarray(rotation, dtype=np.float64)
    best, best_err = None, np.inf
    for x, z in AXIS_PERMUTATIONS:
        m = permutation_matrix(x, z)
        r = box.rotation @ m
        err = float(rotation_error_deg(r, rot))
        if err < best_err - 1e-9:
            best, best_err = (r, np.abs(m).T @ box.size), err
    return PoseState(center=box.center.copy(), rotation=best[0], size=best[1])


def capture_rgb(capture: PosedCapture, frame: int) -> np.ndarray:
    """(H, W, 3) uint8 colour of ``frame`` at the depth's resolution; a grey depth shading when there is none."""
    depth = capture.depths[frame]
    if capture.colors is not None:
        rgb = np.asarray(capture.colors[frame])
        if rgb.shape[:2] != depth.shape or rgb.ndim != 3 or rgb.shape[2] != 3:
            raise CaptureError(f"frame {frame}: colour {rgb.shape} does not match depth {depth.shape}; load both "
                               "at one resolution (load_7scenes(..., downsample=f, load_color=True) does)")
        return np.ascontiguousarray(rgb, dtype=np.uint8)
    valid = depth > 0
    shade = np.zeros(depth.shape, np.uint8)
    if valid.any():
        lo, hi = np.quantile(depth[valid], [0.02, 0.98])
        shade[valid] = np.clip(255 - 200 * (depth[valid] - lo) / max(hi - lo, 1e-6), 40, 255).astype(np.uint8)
    return np.repeat(shade[..., None], 3, axis=2)


def bundle_frames(bundle: EvidenceBundle, capture: PosedCapture, max_frames: int = 4) -> list[Frame]:
    """The bundle's views as task frames, largest mask first (ties: earlier view), at most ``max_frames``."""
    if not bundle.views:
        raise CaptureError(f"node {bundle.node_id} ({bundle.cue}) has no views to build task frames from")
    if max_frames < 1:
        raise CaptureError(f"max_frames must be >= 1, got {max_frames}")
    area = [int(np.count_nonzero(m)) for m in bundle.masks]
    order = sorted(range(len(bundle.views)), key=lambda i: (-area[i], bundle.views[i]))[:max_frames]
    frames = []
    for i in order:
        f = bundle.views[i]
        if not 0 <= f < len(capture):
            raise CaptureError(f"node {bundle.node_id}: view {f} is not a frame of the {len(capture)}-frame capture")
        mask = np.asarray(bundle.masks[i], dtype=bool)
        if mask.shape != capture.depths.shape[1:]:
            raise CaptureError(f"node {bundle.node_id}: mask {mask.shape} does not match depth {capture.depths.shape[1:]}")
        frames.append(Frame(rgb=capture_rgb(capture, f), depth=np.asarray(capture.depths[f], dtype=np.float32),
                            K=np.asarray(capture.intrinsics[f], dtype=np.float64),
                            cam_to_world=_rigid(capture.poses[f]), mask=mask,
                            box2d=np.asarray(bundle.boxes2d[i], dtype=np.float64)))
    return frames


def _rigid(c2w: np.ndarray) -> np.ndarray:
    """Re-orthonormalise a tracker's nearly rigid pose (7-Scenes rotations are off by up to 4e-4)."""
    t = np.asarray(c2w, dtype=np.float64).copy()
    t[:3, :3] = orthonormalize(t[:3, :3])
    t[3] = [0.0, 0.0, 0.0, 1.0]
    return t


def bundle_to_task(bundle: EvidenceBundle, capture: PosedCapture, asset: trimesh.Trimesh, *, scene_points: np.ndarray,
                   scene_colors: np.ndarray, task_id: str, target: PoseState | None = None,
                   object_points: np.ndarray | None = None, dataset: str = "synthetic-room", max_frames: int = 4,
                   mismatch: str = "generated", provenance: dict | None = None) -> Task:
    """A GizmoAct task for one scene-graph node (see the module docstring).

    Args:
        bundle: the node.
        capture: the capture the node was parsed from (its views index into it).
        asset: canonical mesh from an ``AssetGenerator``.
        scene_points, scene_colors: the capture's fused cloud, (N, 3) float32 / uint8.
        task_id: unique id of the task (the env keys its renderer cache on it).
        target: the true object's box (synthetic captures), or None when unknown.
        object_points: surface samples of the true object (world), or None (then the node's points).
        dataset: ``Task.dataset`` label.
        max_frames: most views kept.
        mismatch: ``Task.mismatch`` label (how the asset was made).
        provenance: extra provenance entries.

    Returns:
        The task; ``x0 = placement_pose(bundle)``.
    """
    x0 = placement_pose(bundle)
    frames = bundle_frames(bundle, capture, max_frames)
    v = np.asarray(asset.vertices, dtype=np.float64)
    lo, hi = v.min(0), v.max(0)
    if np.abs(hi - lo - 1.0).max() > 1e-3 or np.abs(hi + lo).max() > 1e-3:
        raise CaptureError(f"node {bundle.node_id}: the asset is not canonical (extents {np.round(hi - lo, 4).tolist()})")
    scored = target is not None
    tgt = equivalent_box_nearest(target, x0.rotation) if scored else x0
    if object_points is None or len(object_points) == 0:
        object_points = bundle.points if len(bundle.points) else (v * x0.size) @ x0.rotation.T + x0.center
    prov = {"source": "upstream.bridge", "node_id": int(bundle.node_id), "node_source": bundle.source,
            "views": [int(x) for x in bundle.views], "score": float(bundle.score), "scored": scored,
            "capture": capture.name}
    prov.update(provenance or {})
    return Task(task_id=task_id, scene_points=np.asarray(scene_points, dtype=np.float32),
                scene_colors=np.asarray(scene_colors, dtype=np.uint8), frames=frames, category=bundle.cue,
                referring_text=f"the {bundle.cue}", asset_vertices=v.astype(np.float32),
                asset_faces=np.asarray(asset.faces, dtype=np.int32), asset_colors=None, target=tgt, initial=x0,
                initializer=BRIDGE_INITIALIZER, mismatch=mismatch, symmetry=None,
                object_points=np.asarray(object_points, dtype=np.float32), dataset=dataset, provenance=prov)

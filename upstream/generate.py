"""Asset generation behind the ``AssetGenerator`` protocol (paper Sec. 2.4), in the canonical frame.

An asset is a ``trimesh.Trimesh`` whose axis-aligned box is centred at the origin with unit extents
(``gizmo_gym.tasks.meshes.canonicalize``), so placing it at a box ``(p, R, s)`` is ``p + R (s * v)``.

- ``PointCompletionGenerator``: completes the bundle's partial points in the frame of its representative
  box: mirrors them across the box's vertical mid-planes (man-made objects are mostly symmetric), adds
  their footprint on the box bottom (the supported side is never seen), and takes the convex hull.
- ``LibraryGenerator``: a YCB mesh of the bundle's category (a mismatched library instance, as the
  project's asset-mismatch setting), or a unit box when the category has no member.
- ``placement_pose``: the initial pose of the asset from the representative box (as in the paper).

Imports numpy, trimesh, ``gizmo_gym.pose`` and ``gizmo_gym.tasks.meshes``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
import trimesh

from gizmo_gym.pose import PoseState
from gizmo_gym.tasks.meshes import canonicalize, category_members, load_ycb
from upstream.scene_graph import EvidenceBundle

__all__ = ["AssetGenerator", "PointCompletionGenerator", "LibraryGenerator", "canonical_mesh", "placement_pose",
           "unit_box"]


@runtime_checkable
class AssetGenerator(Protocol):
    """Evidence bundle -> complete asset mesh in the canonical frame."""

    def generate(self, bundle: EvidenceBundle) -> trimesh.Trimesh:
        ...


def unit_box() -> trimesh.Trimesh:
    """The canonical box itself (unit extents at the origin)."""
    return trimesh.creation.box(extents=(1.0, 1.0, 1.0))


def canonical_mesh(vertices: np.ndarray, faces: np.ndarray) -> trimesh.Trimesh:
    """A mesh moved and scaled per axis into the canonical unit box."""
    v, _, _ = canonicalize(vertices)
    return trimesh.Trimesh(vertices=v, faces=np.asarray(faces), process=True)


def placement_pose(bundle: EvidenceBundle) -> PoseState:
    """Initial placement of the bundle's asset: exactly its representative box."""
    return PoseState(center=bundle.box.center.copy(), rotation=bundle.box.rotation.copy(), size=bundle.box.size.copy())


@dataclass
class PointCompletionGenerator:
    """Convex completion of the partial points by mirror symmetry (see the module docstring).

    Attributes:
        mirror: mirror across the box's local x and y mid-planes.
        min_points: below this many points the asset is the unit box.
    """

    mirror: bool = True
    min_points: int = 10

    def generate(self, bundle: EvidenceBundle) -> trimesh.Trimesh:
        box = bundle.box
        local = (np.asarray(bundle.points, float) - box.center) @ box.rotation / box.size  # unit-box coordinates
        local = local[(np.abs(local) <= 0.75).all(axis=1)]  # drop stray points far outside the box
        if len(local) < self.min_points:
            return unit_box()
        parts = [local]
        if self.mirror:
            parts += [local * [-1, 1, 1], local * [1, -1, 1], local * [-1, -1, 1]]
        pts = np.concatenate(parts)
        foot = pts.copy()
        foot[:, 2] = -0.5
        pts = np.concatenate([pts, foot])
        try:
            hull = trimesh.convex.convex_hull(pts)
        except Exception:  # qhull on degenerate (planar) input
            return unit_box()
        if (hull.extents <= 1e-6).any():
            return unit_box()
        return canonical_mesh(hull.vertices, hull.faces)


@dataclass
class LibraryGenerator:
    """A library (YCB) instance of the bundle's category; ``index`` picks among the category's members."""

    index: int = 0

    def generate(self, bundle: EvidenceBundle) -> trimesh.Trimesh:
        members = category_members(bundle.cue)
        if not members:
            return unit_box()
        mesh = load_ycb(members[self.index % len(members)])
        return canonical_mesh(mesh.vertices, mesh.faces)

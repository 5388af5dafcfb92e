"""Scene composition and optional postprocessing (paper Sec. 2.4, "Scene Composition and Postprocessing").

``compose_scene`` turns placed assets (canonical mesh + pose) into one ``trimesh.Scene``: one named node
per object (``"<node_id>_<cue>"``) and the relation graph in the scene's metadata, which the glTF
writer stores as the file's ``extras``; ``write_gltf`` writes a ``.glb``. Optional postprocessing, kept
apart from placement as the paper does: ``snap_to_supporters`` moves each supported object along ``up``
so that its lowest vertex touches its supporter's highest vertex, and ``separate_objects`` pushes apart
objects whose world-axis-aligned boxes interpenetrate, moving the smaller one horizontally along the
axis of least penetration. Imports numpy, trimesh and ``gizmo_gym.pose``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import trimesh

from gizmo_gym.pose import PoseState, transform_points
from upstream.geometry import up_frame
from upstream.scene_graph import Relation

__all__ = ["PlacedAsset", "compose_scene", "write_gltf", "read_gltf_graph", "snap_to_supporters", "separate_objects",
           "world_vertices"]


@dataclass
class PlacedAsset:
    """A canonical asset at a pose: ``world = p + R (s * v)``."""

    node_id: int
    cue: str
    mesh: trimesh.Trimesh
    pose: PoseState

    @property
    def name(self) -> str:
        return f"{self.node_id}_{self.cue.replace(' ', '_')}"


def world_vertices(asset: PlacedAsset) -> np.ndarray:
    """(V, 3) world vertices of a placed asset."""
    return transform_points(asset.pose, np.asarray(asset.mesh.vertices))


def _shift(asset: PlacedAsset, d: np.ndarray) -> PlacedAsset:
    return replace(asset, pose=PoseState(center=asset.pose.center + d, rotation=asset.pose.rotation, size=asset.pose.size))


def snap_to_supporters(assets: list[PlacedAsset], relations: list[Relation], up=(0.0, 0.0, 1.0)) -> list[PlacedAsset]:
    """Move every supported asset along ``up`` onto its supporter (lowest supported first)."""
    u = up_frame(up)[:, 2]
    by_id = {a.node_id: a for a in assets}
    support = [e for e in relations if e.relation == "support" and e.src in by_id and e.dst in by_id]
    support.sort(key=lambda e: (world_vertices(by_id[e.src]) @ u).min())
    for e in support:
        top = (world_vertices(by_id[e.dst]) @ u).max()
        bottom = (world_vertices(by_id[e.src]) @ u).min()
        by_id[e.src] = _shift(by_id[e.src], u * (top - bottom))
    return [by_id[a.node_id] for a in assets]


def separate_objects(assets: list[PlacedAsset], relations: list[Relation] = (), up=(0.0, 0.0, 1.0), *,
                     iterations: int = 20, gap_m: float = 0.002) -> list[PlacedAsset]:
    """Push apart interpenetrating assets (AABB test) horizontally; pairs in a support or containment
    relation are left alone (they touch or nest by design)."""
    u = up_frame(up)
    exempt = {(e.src, e.dst) for e in relations if e.relation in ("support", "containment")}
    exempt |= {(b, a) for a, b in exempt}
    out = list(assets)
    for _ in range(iterations):
        moved = False
        boxes = []
        for a in out:
            q = world_vertices(a) @ u
            boxes.append((q.min(0), q.max(0)))
        for i in range(len(out)):
            for j in range(i + 1, len(out)):
                if (out[i].node_id, out[j].node_id) in exempt:
                    continue
                (lo_i, hi_i), (lo_j, hi_j) = boxes[i], boxes[j]
                pen = np.minimum(hi_i, hi_j) - np.maximum(lo_i, lo_j)
                if (pen <= 0).any():
                    continue
                axis = int(np.argmin(pen[:2]))  # horizontal axis of least penetration
                vol_i, vol_j = np.prod(hi_i - lo_i), np.prod(hi_j - lo_j)
                k, other = (i, j) if vol_i <= vol_j else (j, i)
                sign = 1.0 if (boxes[k][0] + boxes[k][1])[axis] >= (boxes[other][0] + boxes[other][1])[axis] else -1.0
                step = np.zeros(3)
                step[axis] = sign * (pen[axis] + gap_m)
                out[k] = _shift(out[k], u @ step)
                q = world_vertices(out[k]) @ u
                boxes[k] = (q.min(0), q.max(0))
                moved = True
        if not moved:
            break
    return out


def compose_scene(assets: list[PlacedAsset], relations: list[Relation] = (), *, up=(0.0, 0.0, 1.0), snap: bool = False,
                  separate: bool = False) -> trimesh.Scene:
    """One scene of the placed assets, optionally postprocessed; node names ``"<id>_<cue>"``."""
    placed = list(assets)
    if snap:
        placed = snap_to_supporters(placed, list(relations), up)
    if separate:
        placed = separate_objects(placed, list(relations), up)
    scene = trimesh.Scene()
    for a in placed:
        m = a.mesh.copy()
        m.vertices = world_vertices(a)
        scene.add_geometry(m, node_name=a.name, geom_name=a.name)
    scene.metadata["gizmoact"] = {
        "objects": [{"node": a.name, "node_id": a.node_id, "cue": a.cue, "pose": a.pose.to_dict()} for a in placed],
        "relations": [{"src": e.src, "relation": e.relation, "dst": e.dst} for e in relations],
        "up": np.asarray(up, float).tolist(),
    }
    return scene


def write_gltf(scene: trimesh.Scene, path) -> Path:
    """Write the scene as binary glTF (``.glb``) with the graph in ``extras``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    scene.export(path, file_type="glb")
    return path


def read_gltf_graph(path) -> tuple[trimesh.Scene, dict]:
    """Load a ``.glb`` written by ``write_gltf``: the scene and its ``gizmoact`` metadata."""
    scene = trimesh.load(Path(path), force="scene")
    meta = scene.metadata.get("gizmoact")
    if isinstance(meta, str):
        meta = json.loads(meta)
    return scene, meta or {}

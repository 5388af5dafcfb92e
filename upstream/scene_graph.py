"""The object-centric scene graph of Sec. 2.2: nodes are evidence bundles, edges are spatial relations.

``EvidenceBundle`` is the paper's ``E_o = {V_o, M_o, P_o, b_o, c_o}``: the frames that observe the object
(``views``), its per-view masks and 2D boxes (``masks``, ``boxes2d``), its fused partial point cloud
(``points``, world, metres), its representative 3D box (``box``, a ``PoseState``) and its cue (category
or referring text). ``Relation`` is a directed edge ``(src, relation, dst)`` with ``relation`` in
``support`` (src rests on dst), ``containment`` (src inside dst) or ``adjacency`` (stored once, src < dst).

Files: ``save_scene_graph(graph, path)`` writes ``<path>.json`` (everything but arrays) and
``<path>.npz`` (points, bit-packed masks); ``load_scene_graph(path)`` reads both back exactly.
Imports numpy, ``gizmo_gym.pose`` and the upstream errors.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from gizmo_gym.pose import PoseState
from upstream.errors import SceneGraphError

__all__ = ["EvidenceBundle", "Relation", "SceneGraph", "RELATION_TYPES", "save_scene_graph", "load_scene_graph"]

RELATION_TYPES = ("support", "containment", "adjacency")
_FORMAT = "gizmoact-scene-graph/1"


@dataclass(eq=False)
class EvidenceBundle:
    """Multi-view evidence of one object (paper Sec. 2.2).

    Attributes:
        views: frame indices (into the capture) that observe the object, sorted.
        masks: one (H, W) bool mask per view (pixels of the object's observed surface).
        boxes2d: (len(views), 4) float ``[x1, y1, x2, y2]`` per view (x2, y2 exclusive).
        points: (M, 3) float32 fused partial observation of the object, world metres.
        box: representative 3D box ``(center, rotation, size)``.
        cue: category name or referring text.
        score: detection confidence in [0, 1].
        node_id: stable identifier inside the graph.
        source: what produced the node (e.g. ``"detector"``, ``"support-recovery"``, ``"merge"``).
    """

    views: list[int]
    masks: list[np.ndarray]
    boxes2d: np.ndarray
    points: np.ndarray
    box: PoseState
    cue: str
    score: float = 1.0
    node_id: int = -1
    source: str = "detector"

    def __post_init__(self) -> None:
        self.views = [int(v) for v in self.views]
        self.boxes2d = np.asarray(self.boxes2d, dtype=np.float64).reshape(-1, 4)
        self.points = np.asarray(self.points, dtype=np.float32).reshape(-1, 3)
        if len(self.masks) != len(self.views) or len(self.boxes2d) != len(self.views):
            raise SceneGraphError(f"bundle {self.node_id}: {len(self.views)} views but {len(self.masks)} masks and "
                                  f"{len(self.boxes2d)} 2D boxes")
        if not isinstance(self.box, PoseState):
            raise SceneGraphError(f"bundle {self.node_id}: box must be a PoseState")

    @property
    def category(self) -> str:
        return self.cue


@dataclass(frozen=True)
class Relation:
    """A directed spatial relation ``src --relation--> dst`` between node ids."""

    src: int
    relation: str
    dst: int

    def __post_init__(self) -> None:
        if self.relation not in RELATION_TYPES:
            raise SceneGraphError(f"relation must be one of {RELATION_TYPES}, got {self.relation!r}")


@dataclass(eq=False)
class SceneGraph:
    """``G = (V, E)``: evidence-bundle nodes and relation edges, plus the capture it came from."""

    nodes: list[EvidenceBundle]
    edges: list[Relation] = field(default_factory=list)
    capture_name: str = ""
    up: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))

    def node(self, node_id: int) -> EvidenceBundle:
        for n in self.nodes:
            if n.node_id == node_id:
                return n
        raise SceneGraphError(f"no node with id {node_id}")

    def relations_of(self, node_id: int, relation: str | None = None) -> list[Relation]:
        return [e for e in self.edges if node_id in (e.src, e.dst) and (relation is None or e.relation == relation)]

    def supporter_of(self, node_id: int) -> int | None:
        """The node ``node_id`` rests on, if any."""
        for e in self.edges:
            if e.relation == "support" and e.src == node_id:
                return e.dst
        return None


def save_scene_graph(graph: SceneGraph, path) -> tuple[Path, Path]:
    """Write ``<path>.json`` and ``<path>.npz``; returns both paths."""
    base = Path(path)
    if base.suffix in (".json", ".npz"):
        base = base.with_suffix("")
    base.parent.mkdir(parents=True, exist_ok=True)
    arrays: dict[str, np.ndarray] = {}
    nodes = []
    for k, n in enumerate(graph.nodes):
        arrays[f"points_{k}"] = n.points
        if n.masks:
            stack = np.stack([np.asarray(m, dtype=bool) for m in n.masks])
            arrays[f"masks_{k}"] = np.packbits(stack.reshape(len(stack), -1), axis=1)
            mask_shape = list(stack.shape[1:])
        else:
            mask_shape = [0, 0]
        nodes.append({"node_id": n.node_id, "cue": n.cue, "score": float(n.score), "source": n.source,
                      "views": n.views, "boxes2d": n.boxes2d.tolist(), "box": n.box.to_dict(),
                      "mask_shape": mask_shape})
    meta = {"format": _FORMAT, "capture": graph.capture_name, "up": np.asarray(graph.up, float).tolist(),
            "nodes": nodes, "edges": [{"src": e.src, "relation": e.relation, "dst": e.dst} for e in graph.edges]}
    jpath, npath = base.with_suffix(".json"), base.with_suffix(".npz")
    jpath.write_text(json.dumps(meta, indent=1))
    np.savez_compressed(npath, **arrays)
    return jpath, npath


def load_scene_graph(path) -> SceneGraph:
    """Read a graph written by ``save_scene_graph``; raises ``SceneGraphError`` on a missing or corrupt file."""
    base = Path(path)
    if base.suffix in (".json", ".npz"):
        base = base.with_suffix("")
    jpath, npath = base.with_suffix(".json"), base.with_suffix(".npz")
    try:
        meta = json.loads(jpath.read_text())
        arrays = dict(np.load(npath))
    except (OSError, ValueError) as err:
        raise SceneGraphError(f"cannot read scene graph {base}(.json/.npz): {err}") from None
    if meta.get("format") != _FORMAT:
        raise SceneGraphError(f"{jpath} is not a {_FORMAT} file (format={meta.get('format')!r})")
    nodes = []
    try:
        for k, nd in enumerate(meta["nodes"]):
            h, w = nd["mask_shape"]
            nv = len(nd["views"])
            if nv:
                bits = np.unpackbits(arrays[f"masks_{k}"], axis=1, count=h * w).astype(bool)
                masks = list(bits.reshape(nv, h, w))
            else:
                masks = []
            nodes.append(EvidenceBundle(views=nd["views"], masks=masks, boxes2d=np.asarray(nd["boxes2d"]).reshape(-1, 4),
                                        points=arrays[f"points_{k}"], box=PoseState.from_dict(nd["box"]), cue=nd["cue"],
                                        score=nd["score"], node_id=nd["node_id"], source=nd["source"]))
        edges = [Relation(e["src"], e["relation"], e["dst"]) for e in meta["edges"]]
    except (KeyError, TypeError, ValueError) as err:
        raise SceneGraphError(f"{jpath}: corrupt scene graph ({type(err).__name__}: {err})") from None
    return SceneGraph(nodes=nodes, edges=edges, capture_name=meta.get("capture", ""), up=np.asarray(meta["up"], float))

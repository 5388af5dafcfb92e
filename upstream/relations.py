"""Relation inference (support, containment, adjacency) and relation-aware refinement (paper Sec. 2.2).

Relations between node boxes, with heights along ``up`` and horizontal footprints axis-aligned in the
up frame:

- ``support`` (a on b): a's bottom within ``contact_tol_m`` of b's top and at least ``min_overlap`` of
  a's footprint over b's; a is not contained in b. Each node keeps at most one supporter (the best).
- ``containment`` (a in b): the exact oriented-box intersection holds at least ``contain_frac`` of a's
  volume and b is larger.
- ``adjacency`` (a next to b): neither of the above, bottoms within ``contact_tol_m`` of each other and
  footprints closer than ``adjacency_gap_m``; stored once with ``src < dst``.

Refinement (``refine_graph``): merges near-duplicate nodes (same cue and 3D IoU at least ``merge_iou``,
or one contained in the other), splits a node whose fused points form well-separated clusters, and
recovers a missing supporter for a node that rests above the floor on nothing: points of its views in
a thin slab under its bottom, outside every node, that form a horizontal patch seen in at least
``min_views`` views become a new ``support surface`` node. Finally, a supported node's bottom is snapped
onto its supporter's top (support-surface correction). Uses ``gizmo_gym.metrics`` for box overlap.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gizmo_gym.metrics import box_iou_3d, box_volume
from gizmo_gym.pose import PoseState
from gizmo_gym.tasks.capture import backproject, voxel_downsample
from upstream.capture import PosedCapture
from upstream.geometry import (box_heights, cluster_points, footprint_gap, footprint_overlap, gravity_box,
                               points_in_box, up_frame)
from upstream.scene_graph import EvidenceBundle, Relation, SceneGraph

__all__ = ["RelationConfig", "infer_relations", "containment_fraction", "refine_graph", "SUPPORT_CUE"]

SUPPORT_CUE = "support surface"


@dataclass
class RelationConfig:
    """Tolerances of relation inference and refinement (metres unless stated)."""

    contact_tol_m: float = 0.03
    min_overlap: float = 0.3
    contain_frac: float = 0.8
    adjacency_gap_m: float = 0.1
    merge_iou: float = 0.3
    split_gap_m: float = 0.06
    split_min_points: int = 60
    floor_tol_m: float = 0.05
    slab_m: float = 0.025
    min_views: int = 2
    min_patch_points: int = 80
    voxel_m: float = 0.01


def containment_fraction(a: PoseState, b: PoseState) -> float:
    """Fraction of a's volume inside b (exact oriented intersection)."""
    iou = box_iou_3d(a, b)
    va, vb = box_volume(a), box_volume(b)
    inter = iou * (va + vb) / (1.0 + iou)  # from IoU = I / (va + vb - I)
    return float(inter / va) if va > 0 else 0.0


def infer_relations(nodes: list[EvidenceBundle], up=(0.0, 0.0, 1.0), config: RelationConfig | None = None) -> list[Relation]:
    """Support, containment and adjacency edges between the nodes' boxes (see the module docstring)."""
    cfg = config or RelationConfig()
    n = len(nodes)
    hts = [box_heights(nd.box, up) for nd in nodes]
    edges: list[Relation] = []
    contained = set()
    for i in range(n):
        for j in range(n):
            if i != j and box_volume(nodes[j].box) > box_volume(nodes[i].box):
                if containment_fraction(nodes[i].box, nodes[j].box) >= cfg.contain_frac:
                    edges.append(Relation(nodes[i].node_id, "containment", nodes[j].node_id))
                    contained.add((i, j))
    for i in range(n):
        best, best_score = None, 0.0
        for j in range(n):
            if i == j or (i, j) in contained:
                continue
            if abs(hts[i][0] - hts[j][1]) <= cfg.contact_tol_m and hts[j][1] < hts[i][1]:
                ov = footprint_overlap(nodes[i].box, nodes[j].box, up)
                if ov >= cfg.min_overlap and ov > best_score:
                    best, best_score = j, ov
        if best is not None:
            edges.append(Relation(nodes[i].node_id, "support", nodes[best].node_id))
    linked = {(e.src, e.dst) for e in edges} | {(e.dst, e.src) for e in edges}
    for i in range(n):
        for j in range(i + 1, n):
            a, b = nodes[i].node_id, nodes[j].node_id
            if (a, b) in linked:
                continue
            if abs(hts[i][0] - hts[j][0]) <= cfg.contact_tol_m and footprint_gap(nodes[i].box, nodes[j].box, up) <= cfg.adjacency_gap_m:
                edges.append(Relation(min(a, b), "adjacency", max(a, b)))
    return edges


def _merge(a: EvidenceBundle, b: EvidenceBundle, up, voxel_m: float) -> EvidenceBundle:
    views, masks, boxes = list(a.views), list(a.masks), list(a.boxes2d)
    for v, m, bx in zip(b.views, b.masks, b.boxes2d):
        if v in views:
            k = views.index(v)
            masks[k] = masks[k] | m
            x = np.stack([boxes[k], bx])
            boxes[k] = np.array([x[:, 0].min(), x[:, 1].min(), x[:, 2].max(), x[:, 3].max()])
        else:
            views.append(v), masks.append(m), boxes.append(bx)
    order = np.argsort(views)
    pts = np.concatenate([a.points, b.points])
    if len(pts):
        pts, _ = voxel_downsample(pts.astype(np.float64), np.zeros((len(pts), 3), np.uint8), voxel_m)
    keep = a if a.score >= b.score else b
    box = gravity_box(pts, up, quantile=0.01) if len(pts) >= 10 else keep.box
    return EvidenceBundle(views=[views[k] for k in order], masks=[masks[k] for k in order],
                          boxes2d=np.stack([boxes[k] for k in order]) if boxes else np.zeros((0, 4)), points=pts,
                          box=box, cue=keep.cue, score=max(a.score, b.score), node_id=min(a.node_id, b.node_id),
                          source="merge")


def _merge_duplicates(nodes: list[EvidenceBundle], up, cfg: RelationConfig) -> list[EvidenceBundle]:
    nodes = list(nodes)
    changed = True
    while changed:
        changed = False
        for i in range(len(nodes)):
            for j in range(i + 1, len(nodes)):
                a, b = nodes[i], nodes[j]
                if a.cue != b.cue:
                    continue
                small, large = (a, b) if box_volume(a.box) <= box_volume(b.box) else (b, a)
                if box_iou_3d(a.box, b.box) >= cfg.merge_iou or containment_fraction(small.box, large.box) >= cfg.contain_frac:
                    merged = _merge(a, b, up, cfg.voxel_m)
                    nodes = [n for k, n in enumerate(nodes) if k not in (i, j)] + [merged]
                    changed = True
                    break
            if changed:
                break
    return nodes


def _split(node: EvidenceBundle, up, cfg: RelationConfig, next_id: int) -> list[EvidenceBundle]:
    if len(node.points) < 2 * cfg.split_min_points:
        return [node]
    labels = cluster_points(node.points, cfg.split_gap_m, cfg.split_min_points)
    k = labels.max() + 1 if len(labels) else 0
    if k < 2:
        return [node]
    out = []
    for lab in range(k):
        p = node.points[labels == lab]
        out.append(EvidenceBundle(views=node.views, masks=node.masks, boxes2d=node.boxes2d, points=p,
                                  box=gravity_box(p, up, quantile=0.01), cue=node.cue, score=node.score,
                                  node_id=node.node_id if lab == 0 else next_id + lab - 1, source="split"))
    return out


def _recover_support(node: EvidenceBundle, nodes: list[EvidenceBundle], capture: PosedCapture, up, floor_h: float,
                     cfg: RelationConfig, new_id: int) -> EvidenceBundle | None:
    u = up_frame(up)
    bottom, _ = box_heights(node.box, up)
    if bottom <= floor_h + cfg.floor_tol_m:
        return None  # rests on the floor
    centre_local = node.box.center @ u
    radius = 2.0 * max(node.box.size[:2].max(), 0.05)
    patches, views, masks, boxes = [], [], [], []
    for v in node.views:
        pts, idx = backproject(capture.depths[v], capture.intrinsics[v], capture.poses[v])
        q = pts @ u
        sel = (np.abs(q[:, 2] - (bottom - cfg.slab_m / 2)) <= cfg.slab_m / 2 + 0.005)
        sel &= np.linalg.norm(q[:, :2] - centre_local[:2], axis=1) <= radius
        for other in nodes:
            sel &= ~points_in_box(pts, other.box, margin=0.005)
        if sel.sum() >= cfg.min_patch_points // 2:
            patches.append(pts[sel])
            views.append(v)
            h, w = capture.depths[v].shape
            m = np.zeros(h * w, bool)
            m[idx[sel]] = True
            m = m.reshape(h, w)
            rows, cols = np.flatnonzero(m.any(1)), np.flatnonzero(m.any(0))
            masks.append(m)
            boxes.append([cols[0], rows[0], cols[-1] + 1, rows[-1] + 1])
    if len(views) < cfg.min_views:
        return None
    pts = np.concatenate(patches)
    if len(pts) < cfg.min_patch_points:
        return None
    pts, _ = voxel_downsample(pts, np.zeros((len(pts), 3), np.uint8), cfg.voxel_m)
    box = gravity_box(pts, up, quantile=0.02)
    # a support surface: its top at the node's bottom, a thin slab
    size = box.size.copy()
    size[2] = max(size[2], 0.02)
    top = bottom
    center = box.center + u[:, 2] * ((top - size[2] / 2) - box.center @ u[:, 2])
    return EvidenceBundle(views=views, masks=masks, boxes2d=np.asarray(boxes, float), points=pts,
                          box=PoseState(center=center, rotation=box.rotation, size=size), cue=SUPPORT_CUE,
                          score=0.5, node_id=new_id, source="support-recovery")


def _merge_surfaces(surfaces: list[EvidenceBundle], up, cfg: RelationConfig) -> list[EvidenceBundle]:
    """Recovered support patches at one height whose footprints touch are one surface."""
    out = list(surfaces)
    i = 0
    while i < len(out):
        j = i + 1
        while j < len(out):
            a, b = out[i], out[j]
            if abs(box_heights(a.box, up)[1] - box_heights(b.box, up)[1]) <= cfg.contact_tol_m and footprint_gap(a.box, b.box, up) == 0.0:
                m = _merge(a, b, up, cfg.voxel_m)
                _, top = box_heights(a.box, up)
                size = m.box.size.copy()
                size[2] = max(size[2], 0.02)
                u = up_frame(up)[:, 2]
                centre = m.box.center + u * ((top - size[2] / 2) - m.box.center @ u)
                out[i] = EvidenceBundle(m.views, m.masks, m.boxes2d, m.points, PoseState(centre, m.box.rotation, size),
                                        SUPPORT_CUE, m.score, m.node_id, "support-recovery")
                del out[j]
            else:
                j += 1
        i += 1
    return out


def _snap(node: EvidenceBundle, supporter: EvidenceBundle, up) -> EvidenceBundle:
    u = up_frame(up)[:, 2]
    bottom, _ = box_heights(node.box, up)
    _, top = box_heights(supporter.box, up)
    box = PoseState(center=node.box.center + u * (top - bottom), rotation=node.box.rotation, size=node.box.size)
    return EvidenceBundle(node.views, node.masks, node.boxes2d, node.points, box, node.cue, node.score,
                          node.node_id, node.source)


def refine_graph(graph: SceneGraph, capture: PosedCapture, *, floor_height: float | None = None,
                 config: RelationConfig | None = None) -> SceneGraph:
    """Merge near-duplicates, split multi-object nodes, recover missing supporters, re-infer relations and
    snap supported nodes onto their supporters. Returns a new graph."""
    cfg = config or RelationConfig()
    up = graph.up
    nodes = _merge_duplicates(graph.nodes, up, cfg)
    next_id = max([n.node_id for n in nodes] + [-1]) + 1
    split_nodes = []
    for nd in nodes:
        parts = _split(nd, up, cfg, next_id)
        next_id += len(parts) - 1
        split_nodes.extend(parts)
    nodes = split_nodes
    if floor_height is None:
        floor_height = min((box_heights(n.box, up)[0] for n in nodes), default=0.0)
    edges = infer_relations(nodes, up, cfg)
    supported = {e.src for e in edges if e.relation == "support"}
    added = []
    for nd in nodes:
        if nd.node_id in supported or nd.cue == SUPPORT_CUE:
            continue
        if added and any(e.relation == "support" and e.src == nd.node_id for e in infer_relations([nd] + added, up, cfg)):
            continue  # a supporter recovered for an earlier node carries this one too
        rec = _recover_support(nd, nodes + added, capture, up, floor_height, cfg, next_id)
        if rec is not None:
            added.append(rec)
            next_id += 1
    added = _merge_surfaces(added, up, cfg)
    nodes = nodes + added
    edges = infer_relations(nodes, up, cfg)
    by_id = {n.node_id: n for n in nodes}
    # lowest first, so a stack (a on b on c) snaps b onto c before a onto b
    for e in sorted((e for e in edges if e.relation == "support"), key=lambda e: box_heights(by_id[e.src].box, up)[0]):
        by_id[e.src] = _snap(by_id[e.src], by_id[e.dst], up)
    nodes = [by_id[n.node_id] for n in nodes]
    return SceneGraph(nodes=nodes, edges=infer_relations(nodes, up, cfg), capture_name=graph.capture_name, up=up)

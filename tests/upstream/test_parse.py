"""Parse stage: detectors, grouping, representative box, consolidation, relations, refinement, graph files."""

from __future__ import annotations

import numpy as np
import pytest

from gizmo_gym.metrics import box_iou_3d
from gizmo_gym.pose import PoseState
from upstream.errors import SceneGraphError
from upstream.parse import (EvidenceBundle, GeometricDetector, GroundTruthObject, Observation, OracleDetector,
                            ParseConfig, Relation, SceneGraph, consolidate, group_observations, load_scene_graph,
                            parse_capture, representative_box, save_scene_graph)
from upstream.relations import SUPPORT_CUE, infer_relations, refine_graph

KEYS = [0, 3, 6, 9]


def box(c, s, yaw_deg=0.0):
    a = np.deg2rad(yaw_deg)
    r = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])
    return PoseState(center=c, rotation=r, size=s)


def obs(frame, cat, b):
    return Observation(frame=frame, category=cat, score=0.9, box2d=np.zeros(4), box3d=b)


def bundle(node_id, b, cue="object", points=None):
    pts = np.zeros((0, 3)) if points is None else points
    return EvidenceBundle(views=[], masks=[], boxes2d=np.zeros((0, 4)), points=pts, box=b, cue=cue, node_id=node_id)


def best_iou(nodes, gt_box):
    return max(box_iou_3d(n.box, gt_box) for n in nodes)


def test_geometric_detector_finds_every_object_from_depth_alone(world):
    cap, gt, _ = world
    graph = parse_capture(cap, GeometricDetector(min_points=15), keyframes=KEYS)
    objects = [n for n in graph.nodes if n.cue != SUPPORT_CUE]
    assert len(objects) == 3
    for _, gt_box, _ in gt:
        assert best_iou(objects, gt_box) > 0.4
    # the two objects on the table rest on a recovered support surface at the table's height
    surfaces = [n for n in graph.nodes if n.cue == SUPPORT_CUE]
    assert len(surfaces) == 1 and abs(surfaces[0].box.center[2] + surfaces[0].box.size[2] / 2 - 0.40) < 0.02
    supported = {e.src for e in graph.edges if e.relation == "support"}
    on_table = [n.node_id for n in objects if n.box.center[2] > 0.3]
    assert set(on_table) == supported


def test_oracle_pipeline_keeps_true_objects_with_multiview_evidence(world):
    cap, gt, ids = world
    det = OracleDetector([GroundTruthObject(c, b, k) for c, b, k in gt], ids, seed=0)
    graph = parse_capture(cap, det, keyframes=KEYS)
    for cat, gt_box, _ in gt:
        match = max(graph.nodes, key=lambda n: box_iou_3d(n.box, gt_box))
        assert box_iou_3d(match.box, gt_box) > 0.5 and match.cue == cat
        assert len(match.views) >= 6  # consolidation found views beyond the 4 keyframes
        assert all(m.shape == cap.depths.shape[1:] and m.any() for m in match.masks)
        assert len(match.points) > 100


def test_oracle_is_seeded_and_noisy(world):
    cap, gt, ids = world
    objs = [GroundTruthObject(c, b, k) for c, b, k in gt]
    a = OracleDetector(objs, ids, seed=1).detect(cap, 3)
    b = OracleDetector(objs, ids, seed=1).detect(cap, 3)
    assert [o.box3d.center.tolist() for o in a] == [o.box3d.center.tolist() for o in b]
    other = OracleDetector(objs, ids, seed=2).detect(cap, 3)
    assert [o.box3d.center.tolist() for o in other] != [o.box3d.center.tolist() for o in a]
    # the default noise moves every box off the truth
    assert a and all(max(box_iou_3d(o.box3d, g) for _, g, _ in gt) < 0.999 for o in a)
    exact = OracleDetector(objs, ids, seed=1, center_noise_rel=0, size_noise_rel=0, yaw_noise_deg=0, miss_rate=0,
                           false_positives=0, confusion_rate=0).detect(cap, 3)
    assert all(max(box_iou_3d(o.box3d, g) for _, g, _ in gt) > 0.999 for o in exact)
    # without misses: exactly the objects with >= min_pixels visible pixels of valid depth, with their masks
    seen = [(cat, k) for cat, _, k in gt if ((ids[3] == k) & (cap.depths[3] > 0)).sum() >= 30]
    assert len(seen) >= 2 and [o.category for o in exact] == [cat for cat, _ in seen]
    for o, (_, k) in zip(exact, seen):
        np.testing.assert_array_equal(o.mask, (ids[3] == k) & (cap.depths[3] > 0))
    # everything missed: only false positives remain (their scores are drawn in [0.2, 0.6)), none without them
    fps = [o for s in range(10) for o in OracleDetector(objs, ids, seed=s, miss_rate=1.0, false_positives=2.0).detect(cap, 0)]
    assert len(fps) > 0 and all(0.2 <= o.score < 0.6 for o in fps)
    assert all(OracleDetector(objs, ids, seed=s, miss_rate=1.0, false_positives=0.0).detect(cap, f) == []
               for s in range(3) for f in range(len(cap)))


def test_grouping_needs_other_frame_same_category_and_3d_agreement():
    a = box([0, 0, 0.5], [0.1, 0.1, 0.1])
    a2 = box([0.01, 0, 0.5], [0.1, 0.1, 0.1], 10)
    far = box([1.0, 0, 0.5], [0.1, 0.1, 0.1])
    o = [obs(0, "mug", a), obs(1, "mug", a2), obs(1, "bowl", a), obs(0, "mug", a2), obs(2, "mug", far)]
    groups = group_observations(o)
    assert sorted(map(sorted, groups)) == [[0, 1, 3], [2], [4]]
    assert sorted(map(sorted, group_observations(o, semantic=False))) == [[0, 1, 2, 3], [4]]


def test_representative_box_is_the_iou_medoid():
    boxes = [box([0, 0, 0], [1, 1, 1]), box([0.1, 0, 0], [1, 1, 1]), box([0.2, 0, 0], [1, 1, 1]), box([3, 0, 0], [1, 1, 1])]
    rep, consistency = representative_box(boxes)
    assert rep is boxes[1]
    expected = (box_iou_3d(boxes[1], boxes[0]) + box_iou_3d(boxes[1], boxes[2]) + 0.0) / 3
    assert consistency == pytest.approx(expected)
    assert representative_box(boxes[:1]) == (boxes[0], 1.0)


def test_consolidation_rejects_a_box_in_free_space(world):
    cap, gt, _ = world
    true_box = gt[2][1]
    kept = consolidate(cap, true_box)
    assert len(kept) >= 8
    floating = box([-0.2, 0.3, 0.9], [0.2, 0.2, 0.2])  # in the air above the floor, cameras see through it
    assert consolidate(cap, floating) == []
    assert all(e.violation <= 0.25 and e.n_inside >= 20 for e in kept)


def test_relations_on_hand_made_boxes():
    table = bundle(0, box([0, 0, 0.35], [1.0, 0.6, 0.7]))
    mug = bundle(1, box([0.1, 0.0, 0.75], [0.1, 0.1, 0.1]))
    plate = bundle(2, box([0.25, 0.0, 0.71], [0.12, 0.12, 0.02]))
    spoon = bundle(3, box([0.1, 0.0, 0.73], [0.02, 0.02, 0.02]))
    far = bundle(4, box([3.0, 0.0, 0.75], [0.1, 0.1, 0.1]))
    edges = set(infer_relations([table, mug, plate, spoon, far]))
    assert Relation(1, "support", 0) in edges and Relation(2, "support", 0) in edges
    assert Relation(3, "containment", 1) in edges
    assert Relation(1, "adjacency", 2) in edges
    assert not any(4 in (e.src, e.dst) for e in edges)


def test_refinement_merges_duplicates_and_splits_two_objects(world):
    cap, _, _ = world
    rng = np.random.default_rng(0)
    p1 = rng.uniform([-0.05, -0.05, 0.0], [0.05, 0.05, 0.1], (200, 3))
    p2 = p1 + [0.5, 0.0, 0.0]
    a = bundle(0, box([0, 0, 0.05], [0.1, 0.1, 0.1]), "mug", p1)
    b = bundle(1, box([0.01, 0, 0.05], [0.1, 0.1, 0.1]), "mug", p1 + 0.005)
    two = bundle(2, box([0.25, 0, 0.05], [0.6, 0.1, 0.1]), "bowl", np.concatenate([p1 + [0, 1.0, 0], p2 + [0, 1.0, 0]]))
    out = refine_graph(SceneGraph(nodes=[a, b, two]), cap, floor_height=0.0)
    mugs = [n for n in out.nodes if n.cue == "mug"]
    bowls = [n for n in out.nodes if n.cue == "bowl"]
    assert len(mugs) == 1 and mugs[0].source == "merge"
    assert len(bowls) == 2 and all(n.box.size[0] < 0.15 for n in bowls)
    assert len({n.node_id for n in out.nodes}) == len(out.nodes)


def test_scene_graph_round_trip(tmp_path, world):
    cap, gt, ids = world
    graph = parse_capture(cap, OracleDetector([GroundTruthObject(c, b, k) for c, b, k in gt], ids), keyframes=KEYS)
    save_scene_graph(graph, tmp_path / "scene")
    back = load_scene_graph(tmp_path / "scene.json")
    assert [e for e in back.edges] == graph.edges and back.capture_name == graph.capture_name
    for x, y in zip(graph.nodes, back.nodes):
        assert x.views == y.views and x.cue == y.cue and x.node_id == y.node_id and x.box.allclose(y.box)
        np.testing.assert_array_equal(np.stack(x.masks), np.stack(y.masks))
        np.testing.assert_array_equal(x.points, y.points)
    (tmp_path / "scene.json").write_text('{"format": "something else"}')
    with pytest.raises(SceneGraphError):
        load_scene_graph(tmp_path / "scene")
    with pytest.raises(SceneGraphError):
        load_scene_graph(tmp_path / "missing")


class _RecordingDetector:
    """Delegates to another detector and records the frames it is asked about."""

    def __init__(self, inner):
        self.inner, self.frames = inner, []

    def detect(self, capture, frame):
        self.frames.append(frame)
        return self.inner.detect(capture, frame)


def test_uniform_keyframe_config_and_bad_mode(world):
    cap, _, _ = world
    det = _RecordingDetector(GeometricDetector(min_points=15))
    g = parse_capture(cap, det, ParseConfig(keyframes="uniform", n_keyframes=3, refine=False))
    assert det.frames == [0, 6, 11]  # round(j * 11 / 2) over the 12 frames
    assert len(g.nodes) >= 3 and all(n.cue == "object" for n in g.nodes)
    from upstream.errors import CaptureError

    with pytest.raises(CaptureError):
        parse_capture(cap, det, ParseConfig(keyframes="random"))

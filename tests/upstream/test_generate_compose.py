"""Generation (canonical assets), composition to glTF with the graph, postprocessing, scene metrics."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from gizmo_gym.pose import PoseState
from upstream.compose import (PlacedAsset, compose_scene, read_gltf_graph, separate_objects, snap_to_supporters,
                              world_vertices, write_gltf)
from upstream.generate import AssetGenerator, LibraryGenerator, PointCompletionGenerator, placement_pose
from upstream.scene_graph import EvidenceBundle, Relation
from upstream.scene_metrics import (bbox_iou, detection_metrics, match_objects, object_metrics,
                                    scene_reconstruction_metrics)


def bundle(points, box, cue="can"):
    return EvidenceBundle(views=[], masks=[], boxes2d=np.zeros((0, 4)), points=points, box=box, cue=cue)


def box(c, s):
    return PoseState(center=c, rotation=np.eye(3), size=s)


def test_point_completion_is_canonical_and_closes_the_unseen_half():
    rng = np.random.default_rng(0)
    b = box([1.0, 2.0, 0.1], [0.1, 0.2, 0.2])
    # only the +x half of a cylinder-like object was seen
    ang = rng.uniform(-np.pi / 2, np.pi / 2, 300)
    pts = np.stack([0.05 * np.cos(ang), 0.1 * np.sin(ang), rng.uniform(0.0, 0.2, 300)], 1) + [1.0, 2.0, 0.0]
    gen = PointCompletionGenerator()
    assert isinstance(gen, AssetGenerator)
    mesh = gen.generate(bundle(pts, b))
    np.testing.assert_allclose(mesh.bounds, [[-0.5] * 3, [0.5] * 3], atol=1e-9)
    assert mesh.is_watertight and mesh.volume > 0.5  # mirrored: both halves present
    tiny = gen.generate(bundle(pts[:3], b))
    assert np.allclose(tiny.extents, 1.0) and len(tiny.faces) == 12  # falls back to the box
    assert placement_pose(bundle(pts, b)).allclose(b)


def test_library_generator_gives_a_ycb_member_or_a_box():
    mesh = LibraryGenerator().generate(bundle(np.zeros((0, 3)), box([0, 0, 0], [1, 1, 1]), cue="can"))
    np.testing.assert_allclose(mesh.extents, 1.0, atol=1e-9)
    assert len(mesh.faces) > 100
    other = LibraryGenerator().generate(bundle(np.zeros((0, 3)), box([0, 0, 0], [1, 1, 1]), cue="no such thing"))
    assert len(other.faces) == 12


def test_compose_writes_named_nodes_and_the_graph(tmp_path):
    cube = trimesh.creation.box(extents=(1, 1, 1))
    table = PlacedAsset(0, "table", cube, box([0, 0, 0.35], [1.0, 0.6, 0.7]))
    mug = PlacedAsset(1, "mug", cube, box([0.1, 0, 0.80], [0.1, 0.1, 0.1]))  # floats 5 cm above the table
    rel = [Relation(1, "support", 0)]
    scene = compose_scene([table, mug], rel, snap=True)
    path = write_gltf(scene, tmp_path / "scene.glb")
    back, meta = read_gltf_graph(path)
    assert set(back.geometry) == {"0_table", "1_mug"}
    assert meta["relations"] == [{"src": 1, "relation": "support", "dst": 0}]
    mug_back = back.geometry["1_mug"]
    assert mug_back.bounds[0, 2] == pytest.approx(0.70, abs=1e-6)  # snapped onto the table top
    assert meta["objects"][1]["pose"]["center"][2] == pytest.approx(0.75, abs=1e-6)


def test_snap_and_separation():
    cube = trimesh.creation.box(extents=(1, 1, 1))
    floor = PlacedAsset(0, "floor", cube, box([0, 0, -0.05], [4, 4, 0.1]))
    a = PlacedAsset(1, "a", cube, box([0, 0, 0.2], [0.2, 0.2, 0.2]))
    b = PlacedAsset(2, "b", cube, box([0.15, 0.02, 0.1], [0.2, 0.2, 0.2]))
    snapped = snap_to_supporters([floor, a, b], [Relation(1, "support", 0)])
    assert world_vertices(snapped[1])[:, 2].min() == pytest.approx(0.0)
    sep = separate_objects([floor, snapped[1], b], [Relation(1, "support", 0), Relation(2, "support", 0)])
    va, vb = world_vertices(sep[1]), world_vertices(sep[2])
    overlap = np.minimum(va.max(0), vb.max(0)) - np.maximum(va.min(0), vb.min(0))
    assert (overlap <= 1e-9).any()
    assert np.allclose(sep[0].pose.center, floor.pose.center)  # supported pairs are left alone


def test_detection_metrics_on_toys():
    g = [box([0, 0, 0], [1, 1, 1]), box([5, 0, 0], [1, 1, 1])]
    perfect = detection_metrics(g, [0.9, 0.8], g)
    assert perfect == {"map": 1.0, "ap25": 1.0, "ap50": 1.0}
    half = detection_metrics(g[:1], [0.9], g)  # one of two found: recall 0.5 at precision 1
    assert half["map"] == pytest.approx(0.5)
    shifted = box([0.5, 0, 0], [1, 1, 1])  # IoU = 0.5 / 1.5 = 1/3 with g[0]
    r = detection_metrics([shifted], [1.0], g[:1])
    assert r["ap25"] == pytest.approx(1.0) and r["ap50"] == 0.0
    assert r["map"] == pytest.approx(0.6)  # thresholds 0.05..0.30 pass, 0.35..0.50 fail


def test_scene_cd_fscore_and_object_metrics_on_toys():
    a = np.array([[0.0, 0, 0], [1.0, 0, 0]])
    b = a + [0, 0.2, 0]
    m = scene_reconstruction_metrics(a, b)
    assert m["cd_m2"] == pytest.approx(2 * 0.04)  # squared, both directions summed
    assert m["fscore"] == 0.0
    assert scene_reconstruction_metrics(a, a + [0, 0.05, 0])["fscore"] == 1.0
    g = [box([0, 0, 0], [1, 1, 1]), box([5, 0, 0], [1, 1, 1])]
    pairs = match_objects([g[1], box([0.1, 0, 0], [1, 1, 1])], g)
    assert sorted(pairs) == [(0, 1), (1, 0)]
    cube = np.array(list(np.ndindex(2, 2, 2)), float) - 0.5
    assert bbox_iou([cube + [5, 0, 0], cube], [cube, cube + [5, 0, 0]], pairs) == pytest.approx(1.0)
    assert bbox_iou([cube], [cube, cube], [(0, 0)]) == pytest.approx(0.5)
    om = object_metrics([cube * 1.0 + 7.0], [cube], [(0, 0)])  # same shape elsewhere: normalisation removes offset
    assert om["object_cd"] == pytest.approx(0.0) and om["object_fscore"] == 1.0

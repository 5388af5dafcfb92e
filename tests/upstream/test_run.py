"""The bridge (EvidenceBundle -> Task), the typed driver config, the synthetic capture source and the driver."""

from __future__ import annotations

import importlib.util
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from gizmo_gym.config import from_dict
from gizmo_gym.env_config import EnvConfig
from gizmo_gym.errors import ConfigError
from gizmo_gym.metrics import box_iou_3d, rotation_error_deg
from gizmo_gym.pose import AXIS_PERMUTATIONS, PoseState, box_corners, euler_zxy_matrix, permutation_matrix
from gizmo_gym.tasks.capture import intrinsics, orbit_trajectory
from gizmo_gym.tasks.format import validate_task
from gizmo_gym.tasks.scenes import build_layout
from gizmo_gym.tasks.simulate import simulate_capture
from upstream.bridge import BRIDGE_INITIALIZER, bundle_frames, bundle_to_task, capture_rgb, equivalent_box_nearest
from upstream.capture import PosedCapture
from upstream.compose import read_gltf_graph
from upstream.config import RunConfig, load_run_config
from upstream.errors import CaptureError, RunConfigError
from upstream.generate import PointCompletionGenerator
from upstream.parse import GroundTruthObject, OracleDetector, ParseConfig, parse_capture
from upstream.run import (NOOP_ACTION, SceneInput, build_tasks, load_scenes, main, make_detector, real_up, run_episode,
                          run_scene)
from upstream.synthetic import speed_profile_poses, speed_profile_times, synthetic_capture

ROOT = Path(__file__).resolve().parents[2]
CONFIGS = sorted((ROOT / "configs" / "upstream").glob("*.yaml"))
TINY = ROOT / "configs" / "upstream" / "tiny.yaml"


def _benchmark(name: str):
    """``benchmarks/<name>.py`` as a module (``benchmarks`` is a folder of scripts, not an installed package)."""
    spec = importlib.util.spec_from_file_location(f"benchmarks.{name}", ROOT / "benchmarks" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _same_box(a: PoseState, b: PoseState) -> bool:
    ca, cb = box_corners(a), box_corners(b)
    d = np.linalg.norm(ca[:, None] - cb[None], axis=2)
    return bool(d.min(axis=1).max() < 1e-9 and d.min(axis=0).max() < 1e-9)


# ------------------------------------------------------------------ bridge


def test_equivalent_box_is_the_same_box_with_the_nearest_axes():
    r = euler_zxy_matrix(30.0, 10.0, -5.0)
    box = PoseState(center=[0.1, 0.2, 0.3], rotation=r, size=[0.1, 0.2, 0.4])
    for x, z in AXIS_PERMUTATIONS:
        m = permutation_matrix(x, z)
        near = box.rotation @ m @ euler_zxy_matrix(12.0, 0.0, 0.0)  # a guess 12 degrees off a relabelling
        eq = equivalent_box_nearest(box, near)
        assert _same_box(eq, box)
        assert np.allclose(eq.rotation, box.rotation @ m)  # the relabelling nearest the guess
        assert rotation_error_deg(eq.rotation, near) == pytest.approx(12.0, abs=1e-6)


def test_bundle_to_task_frames_poses_and_validity(world):
    cap, gt, ids = world
    graph = parse_capture(cap, OracleDetector([GroundTruthObject(c, b, k) for c, b, k in gt], ids, seed=0),
                          ParseConfig(), keyframes=[0, 3, 6, 9])
    node = max(graph.nodes, key=lambda n: box_iou_3d(n.box, gt[0][1]))
    asset = PointCompletionGenerator().generate(node)
    pts = np.zeros((10, 3), np.float32)
    task = bundle_to_task(node, cap, asset, scene_points=pts, scene_colors=np.zeros((10, 3), np.uint8), task_id="t0",
                          target=gt[0][1], max_frames=3)
    validate_task(task)
    assert task.initializer == BRIDGE_INITIALIZER and task.initial.allclose(node.box)
    assert _same_box(task.target, gt[0][1])  # the true box, possibly with relabelled axes
    assert rotation_error_deg(task.target.rotation, node.box.rotation) <= 45.0 + 1e-6
    assert len(task.frames) == 3
    areas = [int(f.mask.sum()) for f in task.frames]
    assert areas == sorted(areas, reverse=True)  # the best-seen view is the main view
    best = int(np.argmax([m.sum() for m in node.masks]))
    np.testing.assert_array_equal(task.frames[0].depth, cap.depths[node.views[best]])
    np.testing.assert_array_equal(task.frames[0].box2d, node.boxes2d[best])
    assert cap.colors is None  # no colour: the frames carry the capture's grey depth shading
    np.testing.assert_array_equal(task.frames[0].rgb, capture_rgb(cap, node.views[best]))
    # without ground truth the task is unscored and its target is x0
    free = bundle_to_task(node, cap, asset, scene_points=pts, scene_colors=np.zeros((10, 3), np.uint8), task_id="t1")
    assert free.target.allclose(free.initial) and free.provenance["scored"] is False
    assert len(free.object_points) == len(node.points)


def test_bundle_frames_reorthonormalise_tracker_poses(world):
    """A tracker's pose whose rotation is off by ~1e-4 (7-Scenes) becomes the nearest proper rotation."""
    cap, gt, ids = world
    graph = parse_capture(cap, OracleDetector([GroundTruthObject(c, b, k) for c, b, k in gt], ids, seed=0),
                          ParseConfig(), keyframes=[0, 3, 6, 9])
    node = graph.nodes[0]
    noisy = cap.poses.copy()
    noisy[:, :3, :3] += np.random.default_rng(0).normal(0, 1e-4, (len(cap), 3, 3))
    noisy[:, 3] = [1e-5, 0.0, 0.0, 1.0]  # a non-affine last row is replaced too
    skew = PosedCapture(cap.depths, cap.intrinsics, noisy, cap.colors, name=cap.name)
    frames = bundle_frames(node, skew, max_frames=4)
    assert len(frames) >= 2
    for f in frames:
        r = f.cam_to_world[:3, :3]
        assert np.abs(r.T @ r - np.eye(3)).max() < 1e-12 and np.linalg.det(r) > 0
        assert f.cam_to_world[3].tolist() == [0.0, 0.0, 0.0, 1.0]
        assert min(np.abs(r - noisy[v, :3, :3]).max() for v in node.views) < 5e-4  # the nearest rotation


def test_bundle_to_task_rejects_bad_input(world):
    cap, gt, ids = world
    graph = parse_capture(cap, OracleDetector([GroundTruthObject(c, b, k) for c, b, k in gt], ids, seed=0),
                          ParseConfig(), keyframes=[0, 6])
    node = graph.nodes[0]
    import trimesh

    with pytest.raises(CaptureError, match="not canonical"):
        bundle_to_task(node, cap, trimesh.creation.box(extents=(2, 1, 1)), scene_points=np.zeros((1, 3)),
                       scene_colors=np.zeros((1, 3), np.uint8), task_id="bad")
    with pytest.raises(CaptureError, match="max_frames"):
        bundle_to_task(node, cap, trimesh.creation.box(), scene_points=np.zeros((1, 3)),
                       scene_colors=np.zeros((1, 3), np.uint8), task_id="bad", max_frames=0)


def test_capture_rgb_uses_colour_and_checks_its_size(world):
    cap, _, _ = world
    from dataclasses import replace

    coloured = replace(cap, colors=np.full(cap.depths.shape + (3,), 7, np.uint8))
    assert (capture_rgb(coloured, 0) == 7).all()
    wrong = replace(cap, colors=np.zeros((len(cap), 4, 4, 3), np.uint8))
    with pytest.raises(CaptureError, match="does not match depth"):
        capture_rgb(wrong, 0)
    # no colour: grey, black where depth is invalid, brighter when nearer, the nearest 2% white
    d = cap.depths[0].copy()
    d[:5] = 0.0  # a band of invalid depth
    grey = capture_rgb(replace(cap, depths=np.concatenate([d[None], cap.depths[1:]])), 0)
    assert grey.shape == d.shape + (3,) and grey.dtype == np.uint8
    assert (grey[..., 0] == grey[..., 1]).all() and (grey[..., 0] == grey[..., 2]).all()
    g, valid = grey[..., 0].astype(int), d > 0
    assert (g[~valid] == 0).all() and g[valid].min() >= 40
    order = np.argsort(d[valid], kind="stable")
    assert (np.diff(g[valid][order]) <= 0).all()  # monotone in depth
    assert (g[valid][d[valid] <= np.quantile(d[valid], 0.02)] == 255).all()
    assert len(np.unique(g[valid])) > 50  # a shading, not a constant


# ------------------------------------------------------------------ config


@pytest.mark.parametrize("path", CONFIGS, ids=[p.name for p in CONFIGS])
def test_every_shipped_config_loads(path):
    cfg = load_run_config(path)
    assert isinstance(cfg, RunConfig) and cfg.name == path.stem


def test_config_rejects_unknown_keys_and_bad_values(tmp_path):
    with pytest.raises(RunConfigError, match=r"unknown config key\(s\) parse.treshold"):
        from_dict(RunConfig, {"parse": {"treshold": 0.4}})
    with pytest.raises(RunConfigError, match="detector.kind"):
        from_dict(RunConfig, {"detector": {"kind": "yolo"}})
    with pytest.raises(RunConfigError, match="detector.oracle: unknown keys"):
        from_dict(RunConfig, {"detector": {"oracle": {"objects": []}}})
    with pytest.raises(RunConfigError, match="synthetic.speed_variation"):
        from_dict(RunConfig, {"synthetic": {"speed_variation": 1.0}})
    with pytest.raises(RunConfigError, match=r"synthetic.depth_noise.dropout: expected float"):
        from_dict(RunConfig, {"synthetic": {"depth_noise": {"dropout": "some"}}})
    with pytest.raises(RunConfigError, match=r"parse.up: expected 3 values"):
        from_dict(RunConfig, {"parse": {"up": [0, 1]}})
    cfg = from_dict(RunConfig, {"parse": {"relations": {"merge_iou": 0.5}, "up": [0, 1, 0]},
                                "synthetic": {"families": ["room"], "depth_noise": {"dropout": 0.01}}})
    assert cfg.parse.relations.merge_iou == 0.5 and cfg.synthetic.families == ("room",)
    assert cfg.parse.up == (0.0, 1.0, 0.0) and cfg.synthetic.depth_noise.dropout == 0.01
    # the file is named; RunConfigError is the project's one ConfigError
    bad = tmp_path / "bad.yaml"
    bad.write_text("generator: {kind: diffusion}\n")
    with pytest.raises(ConfigError, match=r"bad.yaml: generator.kind: expected 'completion' or 'library'"):
        load_run_config(bad)
    assert RunConfigError is ConfigError and issubclass(RunConfigError, ValueError)


SYNTHETIC_BAD = [  # (synthetic section of a YAML driver config, field, what is allowed and the value shown)
    ("{voxel_m: 0}", "voxel_m", "a finite number > 0.0, got 0.0"),
    ("{voxel_m: .nan}", "voxel_m", "a finite number > 0.0, got nan"),
    ("{near_duplicate_prob: 2}", "near_duplicate_prob", "a finite number in [0.0, 1.0], got 2.0"),
    ("{object_names: []}", "object_names", "a non-empty list of YCB names (gizmo_gym.tasks.meshes.ycb_names(), "
                                           "e.g. '025_mug'), got []"),
    ("{object_names: [025_mug, 999_unicorn]}", "object_names", "a non-empty list of YCB names"),
    ("{base_seed: -1}", "base_seed", "an integer >= 0, got -1"),
    ("{hfov_deg: 180}", "hfov_deg", "a finite number in (0.0, 180.0), got 180.0"),
    ("{max_points: 0}", "max_points", "an integer >= 100, got 0"),
    ("{min_visible_px: -1}", "min_visible_px", "an integer >= 0, got -1"),
    ("{speed_variation: .nan}", "speed_variation", "a finite number in [0.0, 1.0), got nan"),
    ("{max_attempts: 0}", "max_attempts", "an integer >= 1, got 0"),
    ("{depth_noise: {dropout: 2}}", "depth_noise.dropout", "a finite number in [0.0, 1.0], got 2.0"),
    ("{depth_noise: {baseline_m: 0}}", "depth_noise.baseline_m", "a finite number > 0.0, got 0.0"),
]


@pytest.mark.parametrize("section,field,allowed", SYNTHETIC_BAD, ids=[b[0] for b in SYNTHETIC_BAD])
def test_synthetic_capture_values_out_of_range_name_file_field_and_range(tmp_path, capsys, section, field, allowed):
    # before: voxel_m 0, near_duplicate_prob 2 and a NaN were accepted, base_seed -1 crashed inside numpy
    bad = tmp_path / "bad.yaml"
    bad.write_text(f"synthetic: {section}\n")
    with pytest.raises(ConfigError) as e:
        load_run_config(bad)
    assert str(e.value).startswith(f"{bad}: synthetic.{field}: expected {allowed}"), str(e.value)
    assert main(["--capture", "synthetic:0", "--policy", "noop", "--config", str(bad)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: {bad}: synthetic.{field}: expected ") and err.count("\n") == 1


def test_env_section_is_the_env_config_and_max_frames_is_the_bridges():
    assert RunConfig().env == EnvConfig(image_size=64, ortho=False)  # no env section: the driver's default
    cfg = from_dict(RunConfig, {"env": {"max_turns": 5, "invalid_action": "reject"}, "bridge": {"max_frames": 3}})
    assert cfg.env == EnvConfig(image_size=64, ortho=False, max_turns=5, invalid_action="reject")  # partial: keeps the rest
    assert cfg.bridge.max_frames == 3
    with pytest.raises(RunConfigError, match="env.num_views: expected an integer from 1 to 4, got 5"):
        from_dict(RunConfig, {"env": {"num_views": 5}})
    with pytest.raises(RunConfigError, match=r"unknown config key\(s\) env.max_frames"):
        from_dict(RunConfig, {"env": {"max_frames": 2}})
    for key, value in (("tasks", "some/dir"), ("task_config", "configs/tasks/tiny.yaml"), ("initializer", "random")):
        with pytest.raises(RunConfigError, match=f"env.{key}: must be null in an upstream config"):
            from_dict(RunConfig, {"env": {key: value}})
    with pytest.raises(RunConfigError, match="bridge.max_frames: expected an integer >= 1"):
        from_dict(RunConfig, {"bridge": {"max_frames": 0}})
    tiny = load_run_config(TINY)
    assert (tiny.env.image_size, tiny.env.ortho, tiny.env.num_views, tiny.bridge.max_frames) == (32, False, 1, 2)


def test_synthetic_capture_is_the_shared_simulator_along_the_speed_profile():
    """Scene 0 of the tiny config: attempts 0 and 1 have a frame without objects, attempt 2 is the capture, made by
    ``gizmo_gym.tasks.simulate`` along the dense orbit picked at the speed profile's times."""
    cfg = load_run_config(TINY).synthetic
    t = synthetic_capture(cfg, 0)
    k = intrinsics(cfg.width, cfg.height, cfg.hfov_deg)
    sims = []
    for attempt in range(3):
        rng = np.random.default_rng([cfg.base_seed, 0, attempt])
        n_obj = int(rng.integers(cfg.objects_per_scene[0], cfg.objects_per_scene[1] + 1))
        layout = build_layout("room", rng, list(cfg.object_names), n_obj, dup_prob=cfg.near_duplicate_prob)
        poses = speed_profile_poses(layout, cfg, rng)
        sims.append(simulate_capture(layout, k, poses, cfg.width, cfg.height, rng, depth_noise=cfg.depth_noise,
                                     voxel_m=cfg.voxel_m, max_points=cfg.max_points, min_object_px=cfg.min_visible_px))
    assert sims[0] is None and sims[1] is None and sims[2] is not None
    sim = sims[2]
    assert t.capture.depths.tobytes() == np.stack(sim.depths).tobytes()
    assert t.capture.poses.tobytes() == np.stack(poses).tobytes() and t.capture.colors.tobytes() == np.stack(sim.rgbs).tobytes()
    assert t.scene_points.tobytes() == sim.points.tobytes() and t.scene_colors.tobytes() == sim.colors.tobytes()
    n = len(layout.objects)
    assert t.names == [o.name for o in layout.objects] and len(t.objects) == n
    np.testing.assert_array_equal(t.instance_ids, np.where(np.stack(sim.ids) < n, np.stack(sim.ids), -1))
    assert (np.stack(sim.ids) >= n).any() and (t.instance_ids < n).all()  # furniture ids become -1


def test_speed_profile_poses_pick_the_dense_orbit_at_the_profile_times():
    cfg = load_run_config(TINY).synthetic
    layout = build_layout("room", np.random.default_rng(3), list(cfg.object_names), 2, dup_prob=0.0)
    n_dense = cfg.num_frames * cfg.dense_factor
    dense = orbit_trajectory(layout.focus, layout.radius, layout.elevation_deg, n_dense, np.random.default_rng(4),
                             arc_deg=layout.arc_deg)
    poses = speed_profile_poses(layout, cfg, np.random.default_rng(4))
    times = speed_profile_times(cfg.num_frames, cfg.speed_variation, cfg.speed_cycles)
    picked = [int(np.argmin([np.abs(p - d).max() for d in dense])) for p in poses]
    assert picked == np.floor(times * (n_dense - 1) + 0.5).astype(int).tolist()
    assert picked[0] == 0 and picked[-1] == n_dense - 1 and len(set(np.diff(picked).tolist())) > 2  # uneven steps


def test_real_up_reads_gravity(tmp_path):
    assert real_up(tmp_path) == (0.0, 0.0, 1.0)
    (tmp_path / "gravity-direction.txt").write_text("0\n0\n-2\n")
    assert real_up(tmp_path) == pytest.approx((0.0, 0.0, 1.0))
    assert real_up(tmp_path, (0, 1, 0)) == (0.0, 1.0, 0.0)
    (tmp_path / "gravity-direction.txt").write_text("0 0\n")
    with pytest.raises(CaptureError, match="3-vector"):
        real_up(tmp_path)


# ------------------------------------------------------------------ driver on a tiny synthetic capture


@pytest.fixture(scope="module")
def tiny():
    cfg = load_run_config(TINY)
    scene = load_scenes("synthetic:0", cfg)[0]
    graph = parse_capture(scene.capture, make_detector(scene, cfg), cfg.parse)
    return cfg, scene, graph


def test_synthetic_capture_has_consistent_ground_truth(tiny):
    cfg, scene, _ = tiny
    t = scene.truth
    assert len(scene.capture) == cfg.synthetic.num_frames and scene.capture.colors is not None
    assert t.instance_ids.shape == scene.capture.depths.shape
    for k, obj in enumerate(t.objects):
        v, _ = t.object_meshes[k]
        local = (v - obj.box.center) @ obj.box.rotation
        assert np.allclose(np.abs(local).max(0), obj.box.size / 2, atol=1e-6)  # the box is the mesh's box
    # every frame shows some object (layouts whose orbit passes behind a wall are redrawn)
    counts = [(t.instance_ids[f] >= 0).sum() for f in range(len(scene.capture))]
    assert min(counts) >= cfg.synthetic.min_visible_px
    again = load_scenes("synthetic:0", cfg)[0]
    np.testing.assert_array_equal(again.capture.depths, scene.capture.depths)


def test_expert_places_assets_better_than_noop_on_the_same_parse(tiny):
    cfg, scene, graph = tiny
    expert = run_scene(scene, "expert", cfg, graph=graph)
    noop = run_scene(scene, "noop", cfg, graph=graph)
    e, n = expert["metrics"], noop["metrics"]
    for k in ("map", "ap25", "ap50"):
        assert e[k] == n[k]  # detection scores the parse, not the placement
    assert e["map"] > 0.5 and expert["n_objects"] >= 2
    assert e["bbox_iou"] > n["bbox_iou"] + 0.05
    assert e["cd_m2_matched"] < n["cd_m2_matched"] and e["fscore_fine_matched"] > n["fscore_fine_matched"]
    matched = [o for o in expert["objects"] if o["true_object"] is not None]
    assert matched and all(o["iou_final"] > 0.9 and o["iou_final"] > o["iou_initial"] for o in matched)
    assert all(o["turns"] == 1 and o["iou_final"] == o["iou_initial"] for o in noop["objects"] if o["true_object"])
    assert all(o["valid"] for o in expert["objects"])


def test_noop_episode_is_one_stop_and_keeps_the_representative_box(tiny):
    cfg, scene, graph = tiny
    node, asset, task, j = build_tasks(scene, graph, cfg)[0]
    assert len(task.frames) == min(len(node.views), cfg.bridge.max_frames) == 2  # the bridge's max_frames
    res = run_episode(task, "noop", cfg)
    assert res.actions == [NOOP_ACTION] and res.turns == 1 and res.final.allclose(node.box)
    assert res.initial_metrics == res.final_metrics and res.valid and res.reasons == []
    with pytest.raises(CaptureError, match="--policy"):
        run_episode(task, "random", cfg)


def test_expert_episode_runs_under_the_configured_env(tiny):
    """The env options of the config reach the env: with the 12-turn budget the expert takes 3+ turns; told by the
    env that only 2 are left, it makes one joint update and stops. The same seed replays the same actions."""
    cfg, scene, graph = tiny
    _, _, task, j = build_tasks(scene, graph, cfg)[0]
    full = run_episode(task, "expert", cfg, seed=3)
    assert 3 <= full.turns <= cfg.env.max_turns and full.valid and full.reward > 1.0 and j is not None
    assert full.actions[-1] == NOOP_ACTION and full.final_metrics["iou_3d"] > 0.9 > full.initial_metrics["iou_3d"]
    assert run_episode(task, "expert", cfg, seed=3).actions == full.actions
    short = run_episode(task, "expert", replace(cfg, env=cfg.env.replace(max_turns=2)), seed=3)
    assert short.turns == 2 and short.actions[-1] == NOOP_ACTION and short.valid
    assert short.actions[0] != full.actions[0] and short.reward > 0


def test_expert_needs_ground_truth(tiny):
    cfg, scene, graph = tiny
    blind = SceneInput(scene.capture, scene.scene_points, scene.scene_colors, None, "upstream:test")
    with pytest.raises(CaptureError, match="needs ground truth"):
        run_scene(blind, "expert", cfg, graph=graph)
    rec = run_scene(blind, "noop", cfg, graph=graph)
    assert "metrics" not in rec and rec["n_objects"] == len(rec["objects"])


def test_cli_writes_graph_scene_and_results(tmp_path, capsys):
    assert main(["--capture", "synthetic:0", "--policy", "expert", "--config", str(TINY), "--out", str(tmp_path)]) == 0
    res = json.loads((tmp_path / "results.json").read_text())
    rec = res["scenes"][0]
    assert res["policy"] == "expert" and res["summary"]["scenes"] == 1
    assert set(rec["metrics"]) >= {"map", "ap25", "ap50", "cd_m2", "fscore", "fscore_fine", "cd_m2_matched",
                                   "fscore_matched", "bbox_iou", "object_cd", "object_fscore"}
    scene_dir = tmp_path / rec["capture"]
    assert (scene_dir / "scene_graph.json").is_file() and (scene_dir / "scene_graph.npz").is_file()
    composed, meta = read_gltf_graph(scene_dir / "scene_expert.glb")
    assert len(meta["objects"]) == rec["n_objects"] + rec["n_supports"]
    assert {o["node"] for o in meta["objects"]} <= set(composed.geometry)
    assert "mean over scenes" in capsys.readouterr().out


def test_cli_errors_are_one_line(tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text("env: {num_views: 9}\n")
    for argv, msg in ((["--capture", "synthetic:0", "--config", str(bad)], "bad.yaml: env.num_views: expected an integer"),
                      (["--capture", "synthetic:x"], "--capture synthetic:x: expected an index")):
        assert main(argv + ["--policy", "noop", "--out", str(tmp_path / "out")]) == 2
        err = capsys.readouterr().err
        assert err.startswith("error: ") and msg in err and err.count("\n") == 1
    assert not (tmp_path / "out").exists()


def test_bad_capture_specs():
    cfg = RunConfig()
    with pytest.raises(CaptureError, match="synthetic:"):
        load_scenes("synthetic:x", cfg)
    with pytest.raises(CaptureError, match="neither"):
        load_scenes("/no/such/folder", cfg)


def test_keyframe_benchmark_rows_compare_equal_counts(tiny):
    from upstream import keyframes as kf

    bench = _benchmark("upstream_synthetic")
    keyframe_rows, keyframe_table = bench.keyframe_rows, bench.keyframe_table

    cfg, scene, _ = tiny
    cap, p = scene.capture, cfg.parse
    (row,) = keyframe_rows(scene, cfg, [0.6])
    geo = kf.select_keyframes(cap.depths, cap.intrinsics, cap.poses, delta=p.delta, lam=p.lam, tau=p.tau, threshold=0.6)
    assert row["geo_keyframes"] == geo and row["n_keyframes"] == len(geo) > 1
    assert row["uniform_keyframes"] == kf.uniform_keyframes(len(cap), len(geo))
    index = kf.CoverageIndex(cap.depths, cap.intrinsics, cap.poses, delta=p.delta, seed=1)  # held-out points
    for name in ("geo", "uniform"):
        cov = index.evaluate(row[f"{name}_keyframes"])
        assert (row[f"{name}_coverage"], row[f"{name}_worst"]) == (cov.mean, cov.worst)
        assert 0.0 <= row[f"{name}_worst"] <= row[f"{name}_coverage"] <= 1.0
        assert 0.0 <= row[f"{name}_map"] <= 1.0
    vals = [row[k] for k in ("geo_coverage", "uniform_coverage", "geo_worst", "uniform_worst", "geo_map", "uniform_map",
                             "geo_ap25", "uniform_ap25", "geo_ap50", "uniform_ap50")]
    line = f"| 0.60 | {len(geo):.1f} | " + " | ".join(f"{v:.4f}" for v in vals) + " |"
    assert keyframe_table([row], [0.6]).splitlines()[2] == line

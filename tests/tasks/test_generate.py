"""Synthetic generation: determinism, alignment of the target with the capture, config validation."""

import numpy as np
import pytest

from gizmo_gym.errors import TaskError
from gizmo_gym.tasks.capture import backproject, project_points
from gizmo_gym.tasks.capture import DepthNoise
from gizmo_gym.tasks.format import load_task, save_task, task_path
from gizmo_gym.tasks.initializers import InitializerConfig
from gizmo_gym.tasks.generate import TaskGenConfig, default_config, generate_scene, generate_task
from gizmo_gym.tasks import generate as gen_mod

SAMPLE = range(0, 16)  # two scenes of the default config (8 targets each): one room, one clutter


@pytest.fixture(scope="module")
def tasks():
    return [generate_task(default_config(), s) for s in SAMPLE]


def _iou(a, b):
    inter = max(0.0, min(a[2], b[2]) - max(a[0], b[0])) * max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    return inter / ((a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter)


def test_families_and_fields(tasks):
    assert {t.dataset for t in tasks} == {"synthetic-room", "synthetic-clutter"}
    for t in tasks:
        assert 1 <= len(t.frames) <= 4 and t.frames[0].rgb.shape == (240, 320, 3)
        vis = t.provenance["visible_px"]
        assert vis == sorted(vis, reverse=True) and vis[0] == int(t.frames[0].mask.sum())
        assert len(t.scene_points) <= 40_000 and t.mismatch == t.provenance["mismatch"]["kind"]


def test_projected_gt_box_matches_the_mask(tasks):
    """Stated bound: on frames with >= 400 visible px, median IoU(projected GT object, mask box) >= 0.7.

    The projected box is the 2D box of the TRUE object's surface samples (what the mask outlines when
    unoccluded); occlusion only shrinks the mask, hence a median rather than a minimum."""
    ious = []
    for t in tasks:
        for f in t.frames:
            if f.mask.sum() < 400:
                continue
            uv, z = project_points(t.object_points.astype(np.float64), f.K, f.cam_to_world)
            assert (z > 0).all()
            proj = np.array([uv[:, 0].min() - 0.5, uv[:, 1].min() - 0.5, uv[:, 0].max() + 0.5, uv[:, 1].max() + 0.5])
            proj = np.clip(proj, 0, [f.width, f.height, f.width, f.height])
            ious.append(_iou(proj, f.box2d))
    assert len(ious) >= 10
    assert np.median(ious) >= 0.7, np.round(ious, 2)


def test_target_box_contains_the_observed_points(tasks):
    for t in tasks:
        f = t.frames[0]
        pts = backproject(f.depth, f.K, f.cam_to_world, f.mask)[0]
        local = (pts - t.target.center) @ t.target.rotation / t.target.size
        # noisy depth (a few mm) and edge pixels may poke out slightly
        inside = (np.abs(local) <= 0.5 + 0.01 / t.target.size.min()).all(1)
        assert inside.mean() > 0.9, (t.task_id, inside.mean())


def test_scene_cloud_is_fused_from_noisy_depth(tasks):
    t = tasks[0]
    # fused from the noisy depth, not taken from the meshes: points near the target deviate from the true
    # surface by millimetres (sensor noise + voxel averaging), never by 0 and never by centimetres
    from scipy.spatial import cKDTree

    near = t.scene_points[np.linalg.norm(t.scene_points - t.target.center, axis=1) < 0.5 * t.target.diagonal]
    d = cKDTree(t.object_points).query(near)[0]
    assert len(near) > 20 and 0.0005 < np.median(d) < 0.02


def test_determinism_independent_of_cache(tmp_path):
    cfg = default_config()
    a = generate_task(cfg, 5)
    gen_mod._CACHE.clear()
    b = generate_task(cfg, 5)
    pa, pb = save_task(a, task_path(tmp_path / "a", a.task_id)), save_task(b, task_path(tmp_path / "b", b.task_id))
    ta, tb = load_task(pa), load_task(pb)
    for k in ("scene_points", "asset_vertices", "object_points"):
        assert getattr(ta, k).tobytes() == getattr(tb, k).tobytes()
    assert ta.initial.allclose(tb.initial, atol=0) and ta.frames[0].rgb.tobytes() == tb.frames[0].rgb.tobytes()
    c = generate_task(cfg, 6)
    assert c.task_id != a.task_id and not c.initial.allclose(a.initial)


def test_tasks_of_one_scene_reuse_its_cached_build(monkeypatch):
    """Seeds 0-7 of the default config (8 targets per scene) build scene 0 once and share its arrays;
    each takes the scene's targets in order (most visible first); seed 8 builds scene 1.
    (The time this saves is measured by ``python benchmarks/tasks.py timing``.)"""
    cfg = default_config()
    gen_mod._CACHE.clear()
    built = []
    real_build = gen_mod._build_scene

    def counting_build(config, scene_index, attempt):
        built.append(scene_index)
        return real_build(config, scene_index, attempt)

    monkeypatch.setattr(gen_mod, "_build_scene", counting_build)
    tasks = [generate_task(cfg, s) for s in range(9)]
    assert built == [0, 1]
    scene = generate_scene(cfg, 0)
    assert built == [0, 1]  # still cached (cache size 2)
    names = [o.name for o in scene.layout.objects]
    for s, t in enumerate(tasks[:8]):
        assert t.provenance["scene_index"] == 0 and t.scene_points is scene.points
        assert t.provenance["ycb_name"] == names[scene.targets[s % len(scene.targets)]], s
        assert t.frames[0].depth is scene.depths[t.provenance["frame_indices"][0]]
    assert tasks[8].provenance["scene_index"] == 1 and tasks[8].scene_points is not scene.points


def test_round_trip_of_a_generated_task(tmp_path, tasks):
    t = tasks[3]
    back = load_task(save_task(t, tmp_path / f"{t.task_id}.task.npz"))
    assert back.frames[-1].depth.tobytes() == t.frames[-1].depth.tobytes()
    assert back.asset_faces.tobytes() == t.asset_faces.tobytes() and back.provenance == t.provenance


def test_config_validation_and_yaml(tmp_path):
    with pytest.raises(TaskError, match="families"):
        TaskGenConfig(families=("kitchen",))
    with pytest.raises(TaskError, match="initializer"):
        TaskGenConfig(initializer="icp")
    with pytest.raises(TaskError, match="unknown config key.*num_frame"):
        TaskGenConfig.from_dict({"num_frame": 3})
    with pytest.raises(TaskError, match="num_frames: expected int"):
        TaskGenConfig.from_dict({"num_frames": "many"})
    # nested configs given as mappings, to the constructor or through the loader, name the nested field
    direct = TaskGenConfig(depth_noise={"sigma0_m": 0.002}, initializer_config={"boxer_rot_deg": 9.0})
    assert direct.depth_noise == DepthNoise(sigma0_m=0.002) and direct.initializer_config.boxer_rot_deg == 9.0
    with pytest.raises(TaskError, match=r"unknown config key\(s\) depth_noise.sigma\b"):
        TaskGenConfig(depth_noise={"sigma": 0.002})
    with pytest.raises(TaskError, match=r"initializer_config.boxer_rot_deg: expected float"):
        TaskGenConfig.from_dict({"initializer_config": {"boxer_rot_deg": "big"}})
    with pytest.raises(TaskError, match=r"unknown config key\(s\) initializer_config.boxer_rot"):
        InitializerConfig.from_dict({"boxer_rot": 1.0})
    p = tmp_path / "c.yaml"
    p.write_text("name: t\nnum_frames: 12\ndepth_noise: {sigma0_m: 0.002}\ninitializer_config: {random_rot_deg: 90}\n")
    c = TaskGenConfig.from_yaml(p)
    bad = tmp_path / "bad.yaml"
    bad.write_text("depth_noise: {dropout: lots}\n")
    with pytest.raises(TaskError, match=r"bad.yaml: depth_noise.dropout: expected float"):
        TaskGenConfig.from_yaml(bad)
    assert c.num_frames == 12 and c.depth_noise.sigma0_m == 0.002 and c.initializer_config.random_rot_deg == 90
    assert c.fingerprint() != TaskGenConfig().fingerprint()
    with pytest.raises(TaskError, match="seed"):
        generate_task(default_config(), -1)

"""The env's observation options ``ortho_axes``, ``overlay_asset``, ``overlay_gizmo``, ``captions`` and ``cloud``."""

import dataclasses

import numpy as np
import pytest

from gizmo_gym.config import from_dict
from gizmo_gym.env import GizmoPlacementEnv
from gizmo_gym.env_config import EnvConfig, make_env
from gizmo_gym.errors import ConfigError, TaskError
from gizmo_gym.render.overlay import AXIS_COLORS, BOX_COLOR, _text_patch
from gizmo_gym.tasks.capture import backproject

S = 64
ROTATE = '<update_pose>{"rotate":{"z":20.0}}</update_pose>'
AXES_RULE = r"expected a non-empty list of distinct axes from x, y, z, \+x, -x, \+y, -y, \+z, -z"


@pytest.mark.parametrize("kw, match", [
    (dict(ortho_axes=["x", "w"]), rf"^env\.ortho_axes: {AXES_RULE}, got \('x', 'w'\)$"),
    (dict(ortho_axes=["z", "+z"]), rf"^env\.ortho_axes: 'z' and '\+z' are the same view \+z; {AXES_RULE}"),
    (dict(ortho_axes=["-x", "y", "-X"]), r"^env\.ortho_axes: '-x' and '-X' are the same view -x"),
    (dict(ortho_axes=[]), rf"^env\.ortho_axes: {AXES_RULE}, got \(\)$"),
    (dict(ortho_axes="z"), rf"^env\.ortho_axes: {AXES_RULE}, got 'z'$"),  # a string is not a list of axes
    (dict(ortho_axes=[1]), rf"^env\.ortho_axes: {AXES_RULE}, got \(1,\)$"),
    (dict(overlay_asset=1), r"^env\.overlay_asset: expected true or false, got 1$"),
    (dict(overlay_gizmo=None), r"^env\.overlay_gizmo: expected true or false, got None$"),
    (dict(captions="no"), r"^env\.captions: expected true or false, got 'no'$"),
    (dict(cloud="object"), r"^env\.cloud: expected one of \['scene', 'target'\], got 'object'$"),
])
def test_bad_observation_options_raise_one_line_config_errors(tasks, kw, match):
    with pytest.raises(ConfigError, match=match):
        EnvConfig(**kw).validate()
    with pytest.raises(ConfigError, match=match):  # the env checks them through EnvConfig too
        GizmoPlacementEnv(tasks=tasks, image_size=S, **kw)


def test_ortho_axes_from_yaml_or_python_lists_are_stored_as_a_tuple():
    yaml_cfg = from_dict(EnvConfig, {"ortho_axes": ["-z", "x"]}).validate()
    py_cfg = EnvConfig(ortho_axes=["-z", "x"]).validate()
    assert yaml_cfg.ortho_axes == py_cfg.ortho_axes == ("-z", "x") and yaml_cfg == py_cfg
    assert hash(yaml_cfg) == hash(py_cfg) and py_cfg.signed_ortho_axes() == ("-z", "+x")
    assert EnvConfig().signed_ortho_axes() == ("+x", "+y", "+z")


def _default_env(task, **kw):
    env = GizmoPlacementEnv(tasks=[task], image_size=S, **kw)
    obs, info = env.reset(seed=0)
    return env, obs, info


def test_ortho_axes_choose_the_orthographic_views(tasks):
    default, d_obs, _ = _default_env(tasks[0])
    env, obs, info = _default_env(tasks[0], ortho_axes=["-z"])
    assert env.ortho_axes == ("-z",) and env.max_images == 8  # max(2 + 1, 2 + 6)
    assert info["captions"] == ["main 0: input", "main 0: render", "ortho -z | right -x, up +y"]
    assert obs["image_valid"].tolist() == [1, 1, 1, 0, 0, 0, 0, 0] and not obs["images"][3:].any()
    np.testing.assert_array_equal(obs["images"][:2], d_obs["images"][:2])  # the same main pair
    # the -z view is the one the default env's renderer draws for "-z" at this state
    want = default.unwrapped._renderer.render_views(env.state, main_frames=[0], ortho_axes=("-z",))
    assert want[2][0] == info["captions"][2]
    np.testing.assert_array_equal(obs["images"][2], want[2][1])
    default.close()
    env.close()
    # six views in the given order, plus one aux view: 2 + 1 + 6 = 9 images, more than permute_axis's 8
    env = GizmoPlacementEnv(tasks=[tasks[0]], image_size=S, aux_views=1, ortho_axes=("y", "-x", "z", "-y", "x", "-z"))
    obs, info = env.reset(seed=0)
    assert env.observation_space["images"].shape == (9, S, S, 3) and obs["image_valid"].sum() == 9
    assert [c.split(" |")[0] for c in info["captions"][3:]] == ["ortho +y", "ortho -x", "ortho +z", "ortho -y", "ortho +x", "ortho -z"]
    env.close()
    env = make_env(EnvConfig(ortho=False, ortho_axes=("-z",), image_size=S), tasks=tasks[0])  # ortho off: none
    assert env.unwrapped.ortho_axes == () and env.reset(seed=0)[1]["captions"] == ["main 0: input", "main 0: render"]
    env.close()


def _caption_band(caption):
    h, w = _text_patch(caption, 13, (255, 255, 255), 0)[1].shape[:2]
    band = np.zeros((S, S), bool)
    band[: h + 6, : w + 8] = True
    return band


def test_captions_off_changes_only_the_caption_bands_not_the_prompt_or_info(tasks):
    on, off = (GizmoPlacementEnv(tasks=[tasks[0]], image_size=S, captions=c) for c in (True, False))
    for obs_on, obs_off in [(on.reset(seed=0), off.reset(seed=0)), (on.step(ROTATE), off.step(ROTATE)),
                            (on.step("<switch_obs>permute_axis</switch_obs>"), off.step("<switch_obs>permute_axis</switch_obs>"))]:
        (a, *_, info_a), (b, *_, info_b) = obs_on, obs_off
        assert info_b["captions"] == info_a["captions"] and b["prompt"] == a["prompt"]
        assert "main 0: render" in b["prompt"]
        for i, cap in enumerate(info_a["captions"]):
            band = _caption_band(cap)
            np.testing.assert_array_equal(b["images"][i][~band], a["images"][i][~band], err_msg=cap)
            assert (b["images"][i][band] != a["images"][i][band]).any(-1).mean() > 0.3, cap
    on.close()
    off.close()


def test_overlay_options_reach_the_renderer(tasks):
    # the renderer's behaviour is pinned in tests/render/test_render_options.py; here: the env passes them on
    plain, p_obs, _ = _default_env(tasks[0])
    env, obs, info = _default_env(tasks[0], overlay_asset=False, overlay_gizmo=False)
    r = env._renderer
    assert (r.draw_asset, r.draw_gizmo, r.draw_captions) == (False, False, True)
    for i, cap in enumerate(info["captions"][1:], 1):
        img, ref = obs["images"][i], p_obs["images"][i]
        assert not any((img == c).all(-1).any() for c in AXIS_COLORS), cap
        assert any((ref == c).all(-1).any() for c in AXIS_COLORS), cap
        yellow = (ref == BOX_COLOR).all(-1)
        assert (img == BOX_COLOR).all(-1)[yellow].all(), cap
    np.testing.assert_array_equal(obs["images"][0], p_obs["images"][0])
    plain.close()
    env.close()


def _masked_points(task, frames):
    pts, cols = [], []
    for k in frames:
        f = task.frames[k]
        p, idx = backproject(f.depth, f.K, f.cam_to_world, f.mask)
        pts.append(p)
        cols.append(f.rgb.reshape(-1, 3)[idx])
    return np.concatenate(pts), np.concatenate(cols)


def _sorted_rows(points, colors):
    a = np.hstack([np.asarray(points, np.float32).astype(np.float64), colors.astype(np.float64)])
    return a[np.lexsort(a.T[::-1])]


def test_target_cloud_is_the_masked_depth_of_every_frame_with_a_mask(tasks):
    task = tasks[0]
    assert len(task.frames) >= 3 and all(f.mask is not None for f in task.frames)
    # only frames 0 and 2 keep their mask: the cloud is their masked valid depth, with their colours
    frames = [f if k in (0, 2) else dataclasses.replace(f, mask=None) for k, f in enumerate(task.frames)]
    partial = dataclasses.replace(task, frames=frames)
    env, obs, _ = _default_env(partial, cloud="target")
    r = env._renderer
    n_valid = sum(int(((f.depth > 0) & f.mask).sum()) for f in frames if f.mask is not None)
    assert len(r._points) == n_valid > 500
    np.testing.assert_array_equal(_sorted_rows(r._points, r._colors), _sorted_rows(*_masked_points(task, [0, 2])))
    env.step(ROTATE)
    assert env._renderer is r  # built once for the task
    env.close()
    scene, s_obs, _ = _default_env(task)
    assert len(scene._renderer._points) == len(task.scene_points)
    assert not np.array_equal(s_obs["images"][1], obs["images"][1])
    scene.close()


def test_target_cloud_points_render_inside_the_target_mask(tasks):
    # one frame with a mask: every cloud pixel of its render lies in the (letterboxed) mask, grown by a pixel
    task = tasks[0]
    frames = [task.frames[0]] + [dataclasses.replace(f, mask=None) for f in task.frames[1:]]
    task = dataclasses.replace(task, frames=frames)
    env, obs, _ = _default_env(task, cloud="target", overlay_asset=False, overlay_gizmo=False, captions=False,
                               ortho=False)
    img = obs["images"][1].astype(int)
    f = task.frames[0]
    cam = env._renderer.main_camera(0)
    pts = backproject(f.depth, f.K, f.cam_to_world, f.mask)[0]
    uv, _ = cam.world_to_pixels(pts)
    mask = np.zeros((S, S), bool)
    ij = np.rint(uv).astype(int)
    ok = (ij[:, 0] >= 0) & (ij[:, 0] < S) & (ij[:, 1] >= 0) & (ij[:, 1] < S)
    mask[ij[ok, 1], ij[ok, 0]] = True
    grown = mask.copy()
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            grown |= np.roll(np.roll(mask, dy, 0), dx, 1)
    cloud = (np.abs(img - 20).sum(-1) > 0) & ~(img == BOX_COLOR).all(-1)
    assert cloud.sum() > 20 and not (cloud & ~grown).any()
    env.close()


def test_target_cloud_without_any_mask_raises_task_error_naming_the_task(tasks):
    task = dataclasses.replace(tasks[1], frames=[dataclasses.replace(f, mask=None) for f in tasks[1].frames])
    env = GizmoPlacementEnv(tasks=[task], image_size=S, cloud="target")
    with pytest.raises(TaskError, match=rf"task '{task.task_id}': env\.cloud='target' needs the target's mask"):
        env.reset(seed=0)
    env.close()
    ok = GizmoPlacementEnv(tasks=[task], image_size=S)  # the scene cloud needs no mask
    assert ok.reset(seed=0)[0]["image_valid"].sum() == 5
    ok.close()

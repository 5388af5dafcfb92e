"""GizmoPlacement-v0 behaves like a first-class Gymnasium env and implements the paper's loop exactly."""

import dataclasses
import gc
import json
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from scipy.spatial.transform import Rotation

import gizmo_gym  # noqa: F401  (registers the env)
from expert.policy import ExpertPolicy
from gizmo_gym.conversation import build_conversation, observation_images
from gizmo_gym.env import GizmoPlacementEnv
from gizmo_gym.errors import ConfigError
from gizmo_gym.rewards import MAX_REWARD

S = 96  # small images keep the tests fast


def make(tasks, **kw):
    return GizmoPlacementEnv(tasks=tasks, image_size=S, **kw)


def exact_actions(state, target):
    """The actions reaching the target, computed independently of gizmo_gym.pose (scipy, Eq. 5 inverted)."""
    rel = Rotation.from_matrix(np.asarray(state["rotation"]).T @ target.rotation)
    z, x, y = rel.as_euler("ZXY", degrees=True)
    ds = target.size / np.asarray(state["size"]) - 1
    dp = target.rotation.T @ (target.center - np.asarray(state["center"])) / np.asarray(state["size"])
    body = {"rotate": {"z": round(z, 2), "x": round(x, 2), "y": round(y, 2), "order": "ZXY"},
            "translate": dict(zip("xyz", np.round(dp, 2).tolist())), "scale": dict(zip("xyz", np.round(ds, 2).tolist()))}
    return "<update_pose>" + json.dumps(body) + "</update_pose>"


def expert_episode(env, info):
    """Let the clean expert act from the current state until the episode ends.

    Returns the last step's ``(obs, reward, terminated, truncated, info)`` and the action texts."""
    policy, u, texts = ExpertPolicy(seed=0), env.unwrapped, []
    while True:
        texts.append(policy.act(u.state, u.task.target, info["turns_left"], u.task.symmetry))
        obs, r, term, trunc, info = env.step(texts[-1])
        if term or trunc:
            return obs, r, term, trunc, info, texts


def test_registered_and_default_make_works():
    env = gym.make("GizmoPlacement-v0", image_size=S)
    obs, info = env.reset(seed=0)
    # defaults: 1 main view, no aux, ortho: N = max(2 + 0 + 3, 2 + 6) = 8, five images in the default mode
    assert obs["images"].shape == (8, S, S, 3) and obs["images"].dtype == np.uint8
    assert obs["image_valid"].tolist() == [1] * 5 + [0] * 3 and not obs["images"][5:].any()
    assert info["turns_left"] == 12 and env.unwrapped.invalid_action == "terminate"
    assert env.observation_space.contains(obs)
    env.close()


@pytest.mark.parametrize("kw, match", [
    (dict(num_views=5), r"env\.num_views: expected an integer from 1 to 4, got 5"),
    (dict(num_views=2.0), r"env\.num_views: expected an integer from 1 to 4, got 2\.0"),  # not silently truncated
    (dict(aux_views=-1), r"env\.aux_views: expected an integer from 0 to 8, got -1"),
    (dict(image_size=16), r"env\.image_size: expected an integer from 32 to 2048, got 16"),
    (dict(max_turns=0), r"env\.max_turns: expected an integer >= 1, got 0"),
    (dict(asset_points=8), r"env\.asset_points: expected an integer from 16 to 1000000, got 8"),
    (dict(asset_points=0), r"env\.asset_points: expected an integer from 16 to 1000000, got 0"),  # ZeroDivisionError once
    (dict(image_size=np.float64(64)), r"env\.image_size: expected an integer from 32 to 2048, got 64\.0"),  # not truncated
    (dict(ortho="no"), r"env\.ortho: expected true or false, got 'no'"),
    (dict(invalid_action="ignore"), r"env\.invalid_action: expected one of \['terminate', 'reject'\], got 'ignore'"),
    (dict(initializer="sideways"), r"env\.initializer: expected one of .*'boxer'.* or null, got 'sideways'"),
    (dict(render_mode="human"), r"render_mode: expected None or 'rgb_array', got 'human'"),
])
def test_options_are_checked_by_the_one_env_config(tasks, kw, match):
    with pytest.raises(ConfigError, match=match) as err:
        GizmoPlacementEnv(tasks=tasks, **kw)
    assert isinstance(err.value, ValueError)
    if "render_mode" not in kw:  # gym.make answers render_mode="human" with its HumanRendering wrapper
        with pytest.raises(ConfigError, match=match):
            gym.make("GizmoPlacement-v0", tasks=tasks, **kw)


def test_numpy_scalar_options_are_accepted(tasks):
    env = GizmoPlacementEnv(tasks=tasks, image_size=np.int64(S), num_views=np.int32(1), ortho=np.bool_(False))
    obs, _ = env.reset(seed=0)
    # no orthographic views: the capture and its overlay, in a space of max(2, 2 + 6) = 8 images
    assert type(env.image_size) is int and obs["images"].shape == (8, S, S, 3) and obs["image_valid"].sum() == 2
    env.close()


def test_env_config_accepts_numpy_integers_and_bools(tasks):
    from gizmo_gym import EnvConfig, make_env

    cfg = EnvConfig(image_size=np.int64(64), max_turns=np.int32(3), ortho=np.bool_(False)).validate()
    env = make_env(cfg, tasks=tasks)
    obs, info = env.reset(seed=0)
    assert obs["images"].shape == (8, 64, 64, 3) and obs["image_valid"].sum() == 2 and info["turns_left"] == 3
    env.close()
    with pytest.raises(ConfigError, match=r"env\.num_views: expected an integer from 1 to 4, got np\.int64\(5\)"):
        EnvConfig(num_views=np.int64(5)).validate()
    with pytest.raises(ConfigError, match=r"env\.max_turns: expected an integer >= 1, got np\.True_"):
        EnvConfig(max_turns=np.bool_(True)).validate()


def test_task_source_and_task_config_are_public_and_read_only(tasks):
    from gizmo_gym.tasks import default_config, generate_task

    given = list(tasks)
    env = make(given)
    assert env.task_source == tuple(tasks) and env.num_tasks == 2 and env.task_config is None
    given.append(tasks[0])  # the env keeps its own copy of the sequence
    assert env.num_tasks == 2
    for name in ("task_source", "task_config", "num_tasks"):
        with pytest.raises(AttributeError):
            setattr(env, name, None)
    env.reset(options={"task": 1})
    assert env.task.task_id == env.task_source[1].task_id == tasks[1].task_id
    env.close()
    gen = gym.make("GizmoPlacement-v0", image_size=S, initializer="boxer").unwrapped
    assert gen.task_source is None and gen.num_tasks is None
    assert gen.task_config == dataclasses.replace(default_config(), initializer="boxer")
    gen.reset(seed=0, options={"task": 7})  # a generator seed: the task generate_task(task_config, 7)
    assert gen.task.task_id == generate_task(gen.task_config, 7).task_id
    gen.close()


def test_package_offers_env_config_and_make_env_on_first_use():
    code = ("import sys, gizmo_gym; loaded = 'gizmo_gym.env_config' in sys.modules; "
            "from gizmo_gym import EnvConfig, make_env; import gizmo_gym.env_config as m; "
            "print(loaded, EnvConfig is m.EnvConfig, make_env is m.make_env, {'EnvConfig', 'make_env'} <= set(dir(gizmo_gym)), "
            "'env' in dir(gizmo_gym), sorted(k for k in sys.modules if k.startswith('gizmo_gym')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == ["False", "True", "True", "True", "False", "['gizmo_gym',", "'gizmo_gym.config',", "'gizmo_gym.env_config',",
                   "'gizmo_gym.errors']"]


def test_check_env(tasks):
    env = make(tasks)
    check_env(env, skip_render_check=True)  # random text actions are rejected, never raise
    env.close()


def test_info_contract(tasks):
    env = make(tasks)
    obs, info = env.reset(seed=0)
    assert info["turn"] == 0 and info["turns_left"] == 12
    assert set(info["metrics"]) >= {"rotation_error_deg", "translation_error_rel", "log_scale_error", "iou_3d", "giou_3d", "add_sb_m", "add_sb_rel"}
    assert all(type(v) is float for v in info["metrics"].values())
    assert set(info["levels"]) == {"giou", "rotation"} and all(type(v) is int for v in info["levels"].values())
    assert info["action"] == {"name": None, "valid": True, "reason": None, "parsed": None}
    assert np.asarray(info["pose"]["rotation"]).shape == (3, 3)
    # a valid action: parsed is its canonical text (format_action: two decimals, rotate gets its order)
    obs, r, term, trunc, info = env.step('  <update_pose>{"scale":{"y":0.054},"rotate":{"x":-2}}</update_pose>\n')
    assert info["action"] == {"name": "update_pose", "valid": True, "reason": None,
                              "parsed": '<update_pose>{"rotate":{"x":-2.00,"order":"ZXY"},"scale":{"y":0.05}}</update_pose>'}
    obs, r, term, trunc, info = env.step("not an action")
    assert type(info["action"]["valid"]) is bool and info["action"]["valid"] is False
    assert info["action"]["reason"].startswith("no action tag found") and info["action"]["name"] is None
    assert type(term) is bool and type(trunc) is bool and type(r) is float
    assert info["action"]["parsed"] is None
    assert term is True and trunc is False and r == 0.0 and info["turn"] == 2 and info["turns_left"] == 10
    env.close()


def test_exact_actions_reach_the_target_with_maximum_reward(tasks):
    env = make(tasks)
    for task in tasks:
        obs, info = env.reset(seed=0, options={"task": task})
        obs, r, term, trunc, info = env.step(exact_actions(info["pose"], env.unwrapped.task.target))
        assert info["action"]["valid"] and r == 0.0 and not term
        assert info["metrics"]["rotation_error_deg"] < 0.05 and info["metrics"]["giou_3d"] > 0.97
        obs, r, term, trunc, info = env.step("<stop>{}</stop>")
        assert term and not trunc and r == MAX_REWARD
    env.close()


def test_wrong_actions_score_lower_and_invalid_scores_zero(tasks):
    env = make(tasks)
    obs, info = env.reset(seed=0, options={"task": tasks[0]})
    obs, r, term, trunc, info = env.step(exact_actions(info["pose"], env.unwrapped.task.target))
    # 5.5 degrees about the local axis whose cross-section is most square: rotation level 'success',
    # the box changes least
    from gizmo_gym.metrics import box_giou_3d
    from gizmo_gym.pose import PoseState, apply_update_pose

    here = PoseState.from_dict(info["pose"])
    axis = max("xyz", key=lambda a: box_giou_3d(apply_update_pose(here, rotate={a: 5.5}), env.unwrapped.task.target))
    obs, r, term, trunc, info = env.step(f'<update_pose>{{"rotate":{{"{axis}":5.5}}}}</update_pose>')
    obs, r, term, trunc, info = env.step("<stop>{}</stop>")
    assert info["levels"]["rotation"] == 2 and info["levels"]["giou"] >= 2
    assert 0 < r < MAX_REWARD
    obs, info = env.reset(seed=0, options={"task": tasks[0]})
    env.step(exact_actions(info["pose"], env.unwrapped.task.target))
    obs, r, term, trunc, info = env.step('<update_pose>{"rotate":{"x":45}}</update_pose>')
    obs, r, term, trunc, info = env.step("<stop>{}</stop>")
    assert info["levels"]["rotation"] == 0 and r == 0.0
    # an invalid action ends the episode with 0 even from the target
    obs, info = env.reset(seed=0, options={"task": tasks[0]})
    env.step(exact_actions(info["pose"], env.unwrapped.task.target))
    obs, r, term, trunc, info = env.step("<stop>{}</stop> thanks")
    assert term and r == 0.0 and not info["action"]["valid"] and "outside" in info["action"]["reason"]
    env.close()


def test_truncation_gets_no_stop_bonus(tasks):
    # the exact target is GIoU and rotation level 3: 8/8 when the budget runs out, 9/8 with a stop
    env = make(tasks, max_turns=1)
    obs, info = env.reset(seed=0, options={"task": tasks[0]})
    obs, r, term, trunc, info = env.step(exact_actions(info["pose"], env.unwrapped.task.target))
    assert trunc and not term and info["levels"] == {"giou": 3, "rotation": 3} and r == 1.0
    env.close()
    env = make(tasks, max_turns=2)
    obs, info = env.reset(seed=0, options={"task": tasks[0]})
    env.step(exact_actions(info["pose"], env.unwrapped.task.target))
    obs, r, term, trunc, info = env.step("<stop>{}</stop>")
    assert term and not trunc and r == MAX_REWARD == 9 / 8
    env.close()
    # the expert's own actions (several turns), replayed without its final stop: truncated at the target
    for task in tasks:
        env = make(tasks, max_turns=12)
        obs, info = env.reset(seed=0, options={"task": task})
        texts = expert_episode(env, info)[5]
        env.close()
        assert texts[-1] == "<stop>{}</stop>" and len(texts) >= 3
        env = make(tasks, max_turns=len(texts) - 1)
        env.reset(seed=0, options={"task": task})
        for t in texts[:-1]:
            obs, r, term, trunc, info = env.step(t)
        assert trunc and not term and info["levels"] == {"giou": 3, "rotation": 3} and r == 1.0
        env.close()


def test_reject_policy_keeps_state_and_reports_reason(tasks):
    env = make(tasks, invalid_action="reject", max_turns=3)
    obs, info = env.reset(seed=0, options={"task": tasks[0]})
    pose0 = info["pose"]
    obs, r, term, trunc, info = env.step('<update_pose>{"rotate":{"z":500}}</update_pose>')
    assert not term and not trunc and info["pose"] == pose0 and info["turn"] == 1
    assert "rejected" in obs["prompt"] and "outside [-180, 180]" in obs["prompt"]
    env.step("<switch_obs>permute_axis</switch_obs>")
    obs, r, term, trunc, info = env.step('<update_pose>{"translate":{"x":0.01}}</update_pose>')
    assert trunc and not term and info["turn"] == 3 and info["turns_left"] == 0
    env.close()


@pytest.mark.parametrize("mode", ["terminate", "reject"])
def test_an_episode_with_an_invalid_action_scores_zero_in_both_modes(tasks, mode):
    bad = '<update_pose>{"rotate":{"z":500}}</update_pose>'
    for task in tasks:
        env = make(tasks, invalid_action=mode)
        # control: the expert alone reaches the target and stops with the maximum
        obs, info = env.reset(seed=0, options={"task": task})
        assert expert_episode(env, info)[1] == MAX_REWARD
        obs, info = env.reset(seed=0, options={"task": task})
        if mode == "terminate":  # from the exact target, so only the invalid action makes it 0
            env.step(exact_actions(info["pose"], task.target))
        obs, r, term, trunc, info = env.step(bad)
        reason = info["action"]["reason"]
        assert r == 0.0 and not info["action"]["valid"] and reason == "rotate.z=500 is outside [-180, 180]"
        if mode == "terminate":
            assert term and not trunc and info["levels"] == {"giou": 3, "rotation": 3}
            with pytest.raises(RuntimeError):
                env.step("<stop>{}</stop>")
        else:  # the episode goes on with the reason in the prompt; the expert's exact fix and stop score 0
            assert not term and not trunc and f"Your last action was rejected: {reason}" in obs["prompt"]
            obs, r, term, trunc, info = env.step(exact_actions(info["pose"], task.target))
            assert r == 0.0 and not term and "rejected" not in obs["prompt"]
            obs, r, term, trunc, info, texts = expert_episode(env, info)
            assert term and not trunc and texts[-1] == "<stop>{}</stop>" and info["action"]["valid"]
            assert info["levels"] == {"giou": 3, "rotation": 3} and r == 0.0
        env.close()
    if mode == "reject":  # truncated at the target after a rejection: 0 too (without it: 8/8, tested above)
        env = make(tasks, invalid_action=mode, max_turns=2)
        obs, info = env.reset(seed=0, options={"task": tasks[0]})
        env.step(bad)
        obs, r, term, trunc, info = env.step(exact_actions(info["pose"], tasks[0].target))
        assert trunc and info["levels"] == {"giou": 3, "rotation": 3} and r == 0.0
        env.close()


def test_switch_obs_changes_only_the_next_observation(tasks):
    env = make(tasks)
    obs0, info0 = env.reset(seed=0, options={"task": tasks[0]})
    obs1, r, term, trunc, info1 = env.step("<switch_obs>permute_axis</switch_obs>")
    assert info1["pose"] == info0["pose"] and info1["mode"] == "permute_axis"
    assert obs1["image_valid"].sum() == 2 + 6 and "asset -z" in " ".join(info1["captions"])
    assert np.array_equal(obs1["images"][0], obs0["images"][0])  # the main input is the same
    obs2, r, term, trunc, info2 = env.step('<permute_axis>{"x":"y","z":"x"}</permute_axis>')
    assert info2["mode"] == "default" and obs2["image_valid"].sum() == 2 + 3
    assert not np.allclose(info2["pose"]["rotation"], info1["pose"]["rotation"])


def test_truncation_at_max_turns(tasks):
    env = make(tasks, max_turns=4)
    env.reset(seed=0, options={"task": tasks[0]})
    for t in range(4):
        obs, r, term, trunc, info = env.step('<update_pose>{"translate":{"z":0.01}}</update_pose>')
    assert trunc and not term and info["turns_left"] == 0
    with pytest.raises(RuntimeError):
        env.step("<stop>{}</stop>")


def _letterbox(rgb, size):
    """The capture resized into ``size x size`` keeping its aspect, centred on black (docs/observation.md)."""
    from PIL import Image

    h, w = rgb.shape[:2]
    nw, nh = round(w * size / max(h, w)), round(h * size / max(h, w))
    out = np.zeros((size, size, 3), np.uint8)
    y0, x0 = (size - nh) // 2, (size - nw) // 2
    out[y0:y0 + nh, x0:x0 + nw] = np.asarray(Image.fromarray(rgb).resize((nw, nh), Image.BILINEAR))
    return out


@pytest.mark.parametrize("num_views,aux_views", [(2, 2), (4, 0)])
def test_multi_view_observation_layout(tasks, num_views, aux_views):
    small = 64
    env = GizmoPlacementEnv(tasks=tasks, image_size=small, num_views=num_views, aux_views=aux_views)
    n_default, n_switch = 2 * num_views + aux_views + 3, 2 * num_views + 6  # docs/env.md
    n = max(n_default, n_switch)
    assert env.observation_space["images"].shape == (n, small, small, 3)
    task = tasks[0]
    assert len(task.frames) >= num_views + aux_views
    obs0, info0 = env.reset(seed=0, options={"task": task})
    pairs = [c for k in range(num_views) for c in (f"main {k}: input", f"main {k}: render")]
    aux = [f"aux {k}: render" for k in range(num_views, num_views + aux_views)]
    caps = info0["captions"]
    assert caps[: len(pairs) + len(aux)] == pairs + aux
    assert [c.split(" |")[0] for c in caps[len(pairs) + len(aux):]] == ["ortho +x", "ortho +y", "ortho +z"]
    assert obs0["image_valid"].tolist() == [1] * n_default + [0] * (n - n_default)
    assert env.observation_space.contains(obs0)
    assert all(f"{i + 1}. {c}" in obs0["prompt"] for i, c in enumerate(caps))
    imgs = observation_images(obs0)
    assert len(imgs) == n_default
    assert all(not np.array_equal(imgs[i], imgs[j]) for i in range(len(imgs)) for j in range(i))  # all views differ
    # main view k's input is capture frame k (below the caption band), not any other frame
    for k in range(num_views):
        diffs = [np.abs(imgs[2 * k][small // 2:].astype(int) - _letterbox(f.rgb, small)[small // 2:]).mean() for f in task.frames]
        assert diffs[k] < 1.0 and min(d for j, d in enumerate(diffs) if j != k) > 5.0, diffs
    obs1, r, term, trunc, info1 = env.step("<switch_obs>permute_axis</switch_obs>")
    assert obs1["image_valid"].sum() == n_switch and env.observation_space.contains(obs1)
    assert info1["captions"][: len(pairs)] == pairs
    assert [c.split(" |")[0] for c in info1["captions"][len(pairs):]] == [f"asset {a}" for a in ("+x", "-x", "+y", "-y", "+z", "-z")]
    # the conversation builder gets one image part per image, in order
    conv = build_conversation([obs0, obs1], ["<switch_obs>permute_axis</switch_obs>"], as_pil=False)
    users = [m for m in conv["messages"] if m["role"] == "user"]
    assert [sum(p["type"] == "image" for p in m["content"]) for m in users] == [n_default, n_switch]
    want = imgs + observation_images(obs1)
    assert len(conv["images"]) == len(want) and all(np.array_equal(a, b) for a, b in zip(conv["images"], want))
    check_env(env, skip_render_check=True)
    env.close()


def test_seeded_determinism(tasks):
    acts = ['<update_pose>{"rotate":{"z":3}}</update_pose>', "<switch_obs>permute_axis</switch_obs>", '<permute_axis>{"x":"-y","z":"z"}</permute_axis>', "<stop>{}</stop>"]

    def run(init):
        env = make(tasks, initializer=init)
        out = [env.reset(seed=123)]
        out += [env.step(a) for a in acts]
        env.close()
        return out

    for init in (None, "boxer"):
        a, b = run(init), run(init)
        for x, y in zip(a, b):
            ox, oy = x[0], y[0]
            assert np.array_equal(ox["images"], oy["images"]) and ox["prompt"] == oy["prompt"]
            assert json.dumps(x[1:], sort_keys=True, default=str) == json.dumps(y[1:], sort_keys=True, default=str)
    # the seed matters: another seed re-draws another boxer x0
    env = make(tasks, initializer="boxer")
    p123 = env.reset(seed=123, options={"task": 0})[1]["pose"]
    p124 = env.reset(seed=124, options={"task": 0})[1]["pose"]
    assert p123 != p124 and env.reset(seed=123, options={"task": 0})[1]["pose"] == p123
    env.close()


@pytest.mark.parametrize("init", ["random", "boxer", "any6d", "sam3d"])
def test_initializers_redraw_x0(tasks, init):
    from gizmo_gym.metrics import rotation_error_deg
    from gizmo_gym.pose import AXIS_PERMUTATIONS, permutation_matrix
    from gizmo_gym.tasks.initializers import observed_target_points

    # the stored x0 is labelled with another initializer, so the env must re-draw it
    src = [t.with_initial(t.initial, "sam3d" if init != "sam3d" else "random") for t in tasks]
    env = make(src, initializer=init)
    x0 = {}
    for seed in (4, 5):
        obs, info = env.reset(seed=seed, options={"task": 0})
        u = env.unwrapped
        assert u.task.initializer == info["initializer"] == init and u.task.target is src[0].target
        assert info["pose"] == u.task.initial.to_dict() != src[0].initial.to_dict()
        x0[seed] = u.task.initial
    assert env.reset(seed=4, options={"task": 0})[1]["pose"] == x0[4].to_dict()  # same seed, same x0
    env.close()
    x, t = x0[4], src[0].target
    log_s = np.abs(np.log(x.size / t.size))
    if init == "any6d":  # no randomness: the centroid of the observed target points, for every seed
        assert np.allclose(x.center, observed_target_points(src[0]).mean(0)) and x0[5].to_dict() == x.to_dict()
        return
    assert x0[5].to_dict() != x.to_dict()
    if init == "random":  # offset within ±0.5 target sizes per local axis, |log size factor| <= 0.4
        assert np.all(np.abs(t.rotation.T @ (x.center - t.center) / t.size) <= 0.5 + 1e-9) and np.all(log_s <= 0.4 + 1e-9)
    elif init == "sam3d":  # small residuals (5 standard deviations)
        assert rotation_error_deg(x.rotation, t.rotation) < 30 and np.all(log_s < 0.25)
    else:  # boxer: one of the 24 axis re-labellings away from a small rotation, sizes on the local axes
        near = min(rotation_error_deg(x.rotation, t.rotation @ permutation_matrix(a, b)) for a, b in AXIS_PERMUTATIONS)
        assert near < 25 and np.all(log_s < 0.4)


def test_render_rgb_array_composite(tasks):
    env = make(tasks, render_mode="rgb_array")
    obs, info = env.reset(seed=0)
    img = env.render()
    # five images, four per row: two rows, the three empty tiles of the second row filled with 32
    assert img.dtype == np.uint8 and img.shape == (2 * S, 4 * S, 3)
    for i in range(5):
        r, c = divmod(i, 4)
        assert np.array_equal(img[r * S:(r + 1) * S, c * S:(c + 1) * S], obs["images"][i])
    assert (img[S:, S:] == 32).all()
    env.close()


def test_exclude_symmetric(tasks):
    sym = [t for t in tasks if t.symmetry]
    asym = [t for t in tasks if not t.symmetry]
    if not asym:
        pytest.skip("both fixture tasks are symmetric")
    env = make(tasks, exclude_symmetric=True)
    for s in range(6):
        env.reset(seed=s)
        assert not env.unwrapped.task.symmetry
    env.close()
    env = make(tasks)  # the same seeds do draw the symmetric task without the flag
    drawn = []
    for s in range(6):
        env.reset(seed=s)
        drawn.append(bool(env.unwrapped.task.symmetry))
    assert sym and any(drawn)
    env.close()


@pytest.mark.slow
def test_no_memory_growth_over_1000_resets(tasks):
    import resource

    env = make(tasks)
    for i in range(50):  # warm-up: allocator pools, GL driver caches
        env.reset(options={"task": tasks[i % 2]})
        env.step("<stop>{}</stop>")
    gc.collect()
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    for i in range(1000):
        env.reset(options={"task": tasks[i % 2]})  # alternating tasks: the renderer is rebuilt every reset
        env.step("<stop>{}</stop>")
    gc.collect()
    growth_mb = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss0) / 1024
    env.close()
    assert growth_mb < 50, f"peak RSS grew {growth_mb:.1f} MB over 1000 episodes"


def test_scorer_treats_symmetric_copies_with_the_same_box_as_correct(tasks):
    from gizmo_gym.metrics import box_symmetries
    from gizmo_gym.pose import PoseState
    from gizmo_gym.scoring import TaskScorer

    task = next(t for t in tasks if t.symmetry)
    sc = TaskScorer(task)
    tgt = task.target
    assert sc.evaluate(tgt)["add_sb_m"] == 0.0
    for s in box_symmetries(task.symmetry, tgt.size)[1:]:
        m = sc.evaluate(PoseState(center=tgt.center, rotation=tgt.rotation @ s, size=tgt.size))
        assert m["add_sb_m"] == 0.0 and m["rotation_error_deg"] < 1e-6 and m["giou_3d"] == pytest.approx(1.0)


@pytest.mark.slow
def test_async_vector_env_one_context_per_process(tasks):
    # spawn: this test process has rendered already, and Mesa cannot start a context in a forked child
    envs = gym.make_vec("GizmoPlacement-v0", num_envs=2, vectorization_mode="async",
                        vector_kwargs={"context": "spawn"}, tasks=tasks, image_size=S)
    try:
        obs, info = envs.reset(seed=0)
        assert obs["images"].shape == (2, envs.single_observation_space["images"].shape[0], S, S, 3)
        obs, r, term, trunc, info = envs.step(("<stop>{}</stop>", "not an action"))
        assert term.tolist() == [True, True] and info["action"]["valid"].tolist() == [True, False]
        assert r[1] == 0.0
    finally:
        envs.close()

"""GizmoPlacement-v0 behaves like a first-class Gymnasium env and implements the paper's loop exactly."""

import gc
import json

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from scipy.spatial.transform import Rotation

import gizmo_gym  # noqa: F401  (registers the env)
from gizmo_gym.env import GizmoPlacementEnv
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


def test_registered_and_default_make_works():
    env = gym.make("GizmoPlacement-v0", image_size=S)
    obs, info = env.reset(seed=0)
    assert obs["images"].shape[1:] == (S, S, 3) and obs["images"].dtype == np.uint8
    assert env.observation_space.contains(obs)
    env.close()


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
    obs, r, term, trunc, info = env.step("not an action")
    assert type(info["action"]["valid"]) is bool and info["action"]["valid"] is False and info["action"]["reason"]
    assert type(term) is bool and type(trunc) is bool and type(r) is float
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


@pytest.mark.parametrize("init", ["random", "boxer", "any6d", "sam3d"])
def test_initializers_redraw_x0(tasks, init):
    env = make(tasks, initializer=init)
    obs, info = env.reset(seed=4)
    assert env.unwrapped.task.initializer == init
    assert info["metrics"]["rotation_error_deg"] >= 0
    env.close()


def test_render_rgb_array_composite(tasks):
    env = make(tasks, render_mode="rgb_array")
    env.reset(seed=0)
    img = env.render()
    assert img.dtype == np.uint8 and img.shape[2] == 3 and img.shape[0] >= S and img.shape[1] >= 4 * S


def test_exclude_symmetric(tasks):
    sym = [t for t in tasks if t.symmetry]
    asym = [t for t in tasks if not t.symmetry]
    if not asym:
        pytest.skip("both fixture tasks are symmetric")
    env = make(tasks, exclude_symmetric=True)
    for s in range(6):
        env.reset(seed=s)
        assert not env.unwrapped.task.symmetry
    assert sym or asym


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

"""An env can be pickled and deep-copied mid-episode; the copy continues the episode exactly like the original."""

import copy
import json
import pickle

import gymnasium as gym
import numpy as np

import gizmo_gym  # noqa: F401  (registers the env)

S = 48
REST = ['<update_pose>{"translate":{"x":0.1},"scale":{"z":-0.05}}</update_pose>', "not an action",
        '<permute_axis>{"x":"y","z":"x"}</permute_axis>', "<stop>{}</stop>"]


def _same_step(a, b):
    (oa, *ra), (ob, *rb) = a, b
    assert np.array_equal(oa["images"], ob["images"]) and np.array_equal(oa["image_valid"], ob["image_valid"])
    assert oa["prompt"] == ob["prompt"]
    assert json.dumps(ra, sort_keys=True) == json.dumps(rb, sort_keys=True)  # reward, flags, the whole info


def test_pickled_and_deep_copied_envs_continue_the_episode_identically(tasks):
    env = gym.make("GizmoPlacement-v0", tasks=tasks, image_size=S, invalid_action="reject")
    env.reset(seed=3, options={"task": 0})
    env.step('<update_pose>{"rotate":{"z":7.5}}</update_pose>')
    env.step("<switch_obs>permute_axis</switch_obs>")  # mid-episode, in the permute_axis view mode
    copies = [pickle.loads(pickle.dumps(env.unwrapped)), copy.deepcopy(env)]
    assert all(c.unwrapped is not env.unwrapped and c.unwrapped.state.allclose(env.unwrapped.state) for c in copies)
    for a in REST:
        ref = env.step(a)
        for c in copies:
            _same_step(c.step(a), ref)
    assert ref[2] and ref[4]["turn"] == 6 and ref[4]["action"]["valid"]  # ended by the stop
    # the copies go on as envs of their own: the same seeded reset gives the same episode
    ref = env.reset(seed=9)
    for c in copies:
        obs, info = c.reset(seed=9)
        assert np.array_equal(obs["images"], ref[0]["images"]) and info == ref[1]
        c.close()
    env.close()


def test_a_copy_taken_right_after_reset_or_before_any_reset_works(tasks):
    env = gym.make("GizmoPlacement-v0", tasks=tasks, image_size=S)
    fresh = pickle.loads(pickle.dumps(env.unwrapped))  # before reset: nothing to drop
    obs0, info0 = env.reset(seed=1)
    copied = copy.deepcopy(env)
    a = '<update_pose>{"rotate":{"x":-4}}</update_pose>'
    _same_step(copied.step(a), env.step(a))
    obs, info = fresh.reset(seed=1)
    assert np.array_equal(obs["images"], obs0["images"]) and info == info0
    for e in (env, copied, fresh):
        e.close()

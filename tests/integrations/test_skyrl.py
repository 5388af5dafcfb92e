"""``gizmo_gym.integrations.skyrl`` against the installed skyrl-gym (its ``BaseTextEnv``, registry, ``make`` and
``BaseTextEnvStepOutput``; nothing of skyrl is mocked): for the same seeds and action texts the SkyRL env gives the
plain env's rewards, dones and infos, and its image parts decode to exactly the plain env's observation images."""

from __future__ import annotations

import base64
import io
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
import skyrl_gym
from omegaconf import OmegaConf
from PIL import Image
from skyrl_gym.envs.base_text_env import BaseTextEnv, BaseTextEnvStepOutput
from skyrl_gym.envs.registration import deregister

from expert.policy import ExpertPolicy
from gizmo_gym import EnvConfig, make_env
from gizmo_gym.conversation import observation_images
from gizmo_gym.errors import ConfigError
from gizmo_gym.integrations.skyrl import SKYRL_ENV_ID, GizmoSkyRLEnv, register

SYSTEM = "Place the asset; reply with one action tag."
BASE = dict(image_size=64, max_turns=6, system_prompt=SYSTEM)
INVALID = "<move>left</move>"
NUDGE = '<update_pose>{"rotate":{"z":1.0}}</update_pose>'


def decode(part: dict) -> np.ndarray:
    """An image_url part's picture, read with PIL alone (not with the adapter's code)."""
    assert part["type"] == "image_url"
    head, data = part["image_url"]["url"].split(",", 1)
    assert head == "data:image/png;base64"
    im = Image.open(io.BytesIO(base64.b64decode(data)))
    assert im.format == "PNG" and im.mode == "RGB"
    return np.asarray(im)


def check_user(message: dict, obs: dict) -> int:
    """``message`` is ``obs`` as an OpenAI user message: its prompt verbatim, then its images exactly. Returns
    the number of images."""
    assert message["role"] == "user"
    text, *parts = message["content"]
    assert text == {"type": "text", "text": str(obs["prompt"])}
    want = observation_images(obs)
    assert len(parts) == len(want) > 0
    for part, img in zip(parts, want):
        got = decode(part)
        assert got.shape == img.shape and np.array_equal(got, img)
    return len(parts)


def expert(t, policy, u, info):
    return policy.act(u.state, u.task.target, info["turns_left"], u.task.symmetry)


def invalid_at_2(t, policy, u, info):
    return INVALID if t == 2 else expert(t, policy, u, info)


def invalid_switch_expert(t, policy, u, info):
    return INVALID if t == 0 else "<switch_obs>permute_axis</switch_obs>" if t == 1 else expert(t, policy, u, info)


def nudge(t, policy, u, info):
    return NUDGE


# (env options, extras task, extras seed, script, how the episode must end); the endings are mixed on purpose
CASES = {
    "expert_stops": (BASE, 0, 0, expert, "stop"),
    "expert_truncated_two_ortho_axes": (dict(BASE, ortho_axes=["x", "-z"]), 2, 2, expert, "truncated"),
    "invalid_terminates": (BASE, 1, 1, invalid_at_2, "invalid"),
    "reject_then_switch_then_expert": (dict(BASE, invalid_action="reject", ortho=False, max_turns=4), 3, 3,
                                       invalid_switch_expert, "rejected"),
    "task_drawn_from_seed_truncated": (dict(BASE, max_turns=3), None, 11, nudge, "truncated"),
}


@pytest.mark.parametrize("name", list(CASES))
def test_episode_matches_the_plain_env(name):
    options, task, seed, script, ending = CASES[name]
    plain = make_env(EnvConfig(**options))
    sky = skyrl_gym.make(SKYRL_ENV_ID, env_config=OmegaConf.create(options),  # what SkyRL's generator passes
                         extras={"task": task, "seed": seed, "max_turns": options["max_turns"], "data_source": "gizmo"})
    assert isinstance(sky, GizmoSkyRLEnv) and isinstance(sky, BaseTextEnv)

    obs, info = plain.reset(seed=seed, options=None if task is None else {"task": task})
    chat, meta = sky.init([{"role": "user", "content": "placeholder"}])
    assert meta == {"info": info}
    assert len(chat) == 2 and chat[0] == {"role": "system", "content": [{"type": "text", "text": SYSTEM}]}
    counts = [check_user(chat[1], obs)]

    policy, u, infos, texts, t = ExpertPolicy(seed=seed), plain.unwrapped, [], [], 0
    while True:
        text = script(t, policy, u, info)
        texts.append(text)
        obs, reward, term, trunc, info = plain.step(text)
        infos.append(info)
        out = sky.step(text)
        assert set(out) == {"observations", "reward", "done", "metadata"} <= set(BaseTextEnvStepOutput.__annotations__)
        assert type(out["reward"]) is float and out["reward"] == reward
        assert out["done"] is bool(term or trunc)
        assert out["metadata"] == {"info": info, "terminated": term, "truncated": trunc}
        t += 1
        if term or trunc:
            assert out["observations"] == []
            break
        assert reward == 0.0 and len(out["observations"]) == 1
        counts.append(check_user(out["observations"][0], obs))

    assert sky.actions == texts and sky.turns == t
    assert sky.get_metrics() == {
        "turns": float(t), "reward": reward, "stopped": float(info["action"]["name"] == "stop"),
        "truncated": float(trunc), "invalid_actions": float(sum(not i["action"]["valid"] for i in infos)),
        "giou_3d": info["metrics"]["giou_3d"], "rotation_error_deg": info["metrics"]["rotation_error_deg"]}
    if ending == "stop":
        assert term and info["action"]["name"] == "stop" and reward > 1.0  # the stop bonus: a success
    elif ending == "truncated":
        assert trunc and not term and t == options["max_turns"]
    elif ending == "invalid":
        assert term and not info["action"]["valid"] and reward == 0.0 and t == 3
    else:  # rejected at turn 0, went on (switch_obs: the six asset views), still scored 0
        assert not infos[0]["action"]["valid"] and t > 1 and reward == 0.0
        assert counts[:3] == [2, 2, 8]
    plain.close()
    sky.close()


def test_registered_with_skyrl_gym_and_built_from_a_plain_dict():
    spec = skyrl_gym.spec(SKYRL_ENV_ID)
    assert spec.entry_point == "gizmo_gym.integrations.skyrl:GizmoSkyRLEnv"
    env = skyrl_gym.make(SKYRL_ENV_ID, env_config={"image_size": 48, "captions": False}, extras={"task": 4})
    assert isinstance(env, GizmoSkyRLEnv) and env.spec.id == SKYRL_ENV_ID
    assert env.config == EnvConfig(image_size=48, captions=False) and env.max_turns == 12
    chat, _ = env.init([])
    assert [decode(p).shape for p in chat[1]["content"][1:]] == [(48, 48, 3)] * 5
    assert env.get_metrics() == {}
    env.close()


@pytest.mark.parametrize("env_config, extras, match", [
    ({"image_szie": 64}, {}, r"unknown config key\(s\) env\.image_szie"),
    ({"image_size": 16}, {}, r"env\.image_size: expected an integer from 32 to 2048, got 16"),
    ({"image_history": 2}, {}, r"env\.image_history: expected null with skyrl_gym, got 2"),
    ({"max_turns": 6}, {"max_turns": 5}, r"extras\.max_turns \(SkyRL: generator\.max_turns\) is 5 but env\.max_turns is 6"),
    ({}, {"seed": -1}, r"extras\.seed: expected an integer >= 0, got -1"),
])
def test_bad_options_are_refused_at_make(env_config, extras, match):
    with pytest.raises(ConfigError, match=match):
        skyrl_gym.make(SKYRL_ENV_ID, env_config=OmegaConf.create(env_config), extras=extras)


def test_register_sets_defaults_under_the_env_config_of_make():
    register("gizmo_placement_small", env_config={"image_size": 48, "max_turns": 3})
    try:
        # a SkyRL config without an environment.skyrl_gym.<env_class> block: its generator passes {}
        assert skyrl_gym.make("gizmo_placement_small", env_config={}).config == EnvConfig(image_size=48, max_turns=3)
        made = skyrl_gym.make("gizmo_placement_small", env_config=OmegaConf.create({"max_turns": 5}), extras={"max_turns": 5})
        assert made.config == EnvConfig(image_size=48, max_turns=5) and made.max_turns == 5
        register("gizmo_placement_small")  # without defaults: an id already registered is kept
        assert skyrl_gym.make("gizmo_placement_small", env_config={}).config.image_size == 48
        with pytest.raises(ConfigError, match=r"env\.image_size: expected an integer from 32 to 2048, got 8"):
            register("gizmo_placement_bad", env_config={"image_size": 8})
        assert "gizmo_placement_bad" not in skyrl_gym.registry
        with pytest.raises(ConfigError, match=r"unknown config key\(s\) env\.image_szie"):
            register("gizmo_placement_small", env_config={"image_szie": 64})  # the registration in place stays
        assert skyrl_gym.make("gizmo_placement_small", env_config={}).config.image_size == 48
    finally:
        deregister("gizmo_placement_small")


def test_a_call_from_a_second_thread_is_refused_with_the_skyrl_setting_to_use():
    env = skyrl_gym.make(SKYRL_ENV_ID, env_config={"image_size": 48}, extras={"task": 4})
    with ThreadPoolExecutor(1) as pool:  # what SkyRL's generator does with environment.skyrl_gym.max_env_workers > 0
        with pytest.raises(RuntimeError, match=r"set environment\.skyrl_gym\.max_env_workers=0"):
            pool.submit(env.init, []).result()
    chat, _ = env.init([])  # the thread the envs run on still works
    assert [decode(p).shape for p in chat[1]["content"][1:]] == [(48, 48, 3)] * 5
    env.close()

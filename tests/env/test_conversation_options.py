"""The env's ``cloud_color`` and its conversation options ``system_prompt`` and ``image_history``, and that every
conversation builder (expert data, evaluation episodes, GRPO rollouts, the scripted warm-up) takes them from
the env."""

import numpy as np
import pytest

from gizmo_gym.conversation import SYSTEM_PROMPT, build_conversation
from gizmo_gym.env import GizmoPlacementEnv
from gizmo_gym.env_config import EnvConfig, make_env
from gizmo_gym.errors import ConfigError

S = 48
ROTATE = '<update_pose>{"rotate":{"z":20.0}}</update_pose>'


@pytest.mark.parametrize("kw, match", [
    (dict(cloud_color=(255, 255)), r"^env\.cloud_color: expected null or three integers from 0 to 255"),
    (dict(cloud_color=(0, 0, 256)), r"^env\.cloud_color: expected null or three integers from 0 to 255"),
    (dict(cloud_color=(0.5, 0, 0)), r"^env\.cloud_color: expected null or three integers"),
    (dict(system_prompt="  "), r"^env\.system_prompt: expected a non-empty string or null"),
    (dict(system_prompt=3), r"^env\.system_prompt: expected a non-empty string or null"),
    (dict(image_history=0), r"^env\.image_history: expected an integer >= 1 or null, got 0$"),
])
def test_bad_options_raise_one_line_config_errors(kw, match):
    with pytest.raises(ConfigError, match=match):
        EnvConfig(**kw).validate()


def test_cloud_color_paints_every_cloud_point_and_nothing_else(tasks):
    """Same state, ``cloud_color`` white vs captured colours: every pixel that differs is white in the painted
    render (cloud pixels), and the painted render has white where the other shows a captured colour."""
    kw = dict(tasks=tasks[:1], image_size=S, overlay_asset=False, overlay_gizmo=False, captions=False,
              ortho_axes=["z"])
    plain, white = GizmoPlacementEnv(**kw), GizmoPlacementEnv(cloud_color=[255, 255, 255], **kw)
    a, _ = plain.reset(seed=0)
    b, _ = white.reset(seed=0)
    n = int(a["image_valid"].sum())
    for i in range(1, n):  # the overlays (image 0 is the captured input: unchanged)
        diff = np.any(a["images"][i] != b["images"][i], axis=-1)
        assert diff.sum() > 20, i  # the cloud is visible in every overlay of this task
        assert (b["images"][i][diff] == 255).all()
    np.testing.assert_array_equal(a["images"][0], b["images"][0])
    assert white.cloud_color == (255, 255, 255)  # a YAML list is stored as a tuple


def _episode(env, n_steps=2):
    obs, _ = env.reset(seed=0)
    observations, actions = [obs], []
    for _ in range(n_steps):
        obs, *_ = env.step(ROTATE)
        actions.append(ROTATE)
        observations.append(obs)
    return observations, actions


def test_conversation_uses_the_envs_system_prompt_and_image_window(tasks):
    env = make_env(EnvConfig(image_size=S, ortho=False, system_prompt="Place it.", image_history=2), tasks=tasks[:1])
    observations, actions = _episode(env)
    conv = env.unwrapped.conversation(observations, actions[:2])  # 3 observations, awaiting the third action
    ref = build_conversation(observations, actions[:2], system_prompt="Place it.", max_image_turns=2)
    assert conv["messages"] == ref["messages"]
    assert conv["messages"][0]["content"][0]["text"] == "Place it."
    per_turn = 2  # 1 view, no ortho: input + render
    assert len(conv["images"]) == 2 * per_turn  # only the two newest observations keep their images
    users = [m for m in conv["messages"] if m["role"] == "user"]
    assert users[0]["content"][-1]["text"].endswith("(images of this turn omitted)")
    assert [c["type"] for c in users[1]["content"]].count("image") == per_turn
    default = make_env(EnvConfig(image_size=S, ortho=False), tasks=tasks[:1]).unwrapped
    full = default.conversation(observations, actions[:2])
    assert full["messages"][0]["content"][0]["text"] == SYSTEM_PROMPT and len(full["images"]) == 3 * per_turn


def test_every_conversation_builder_takes_the_envs_system_prompt(tmp_path, tasks):
    """Expert data, evaluation episodes and the GRPO rollout prompt all show the env's system prompt."""
    from expert.generate import DataConfig, generate, load_conversations
    from trainers.episodes import run_episode
    from trainers.policies import PolicyInput, ScriptedPolicy

    prompt = "Turn the asset until it fits."
    env_cfg = EnvConfig(image_size=S, ortho=False, max_turns=2, system_prompt=prompt)
    generate(DataConfig(env=env_cfg, num=2, inject=False, shard_size=2), tmp_path / "data", progress=False)
    ds = load_conversations(tmp_path / "data")
    assert [r["messages"][0]["content"][0]["text"] for r in ds] == [prompt, prompt]

    seen = []

    class Spy(ScriptedPolicy):
        def act(self, obs: PolicyInput) -> str:
            seen.append(obs.messages[0]["content"][0]["text"])
            return super().act(obs)

    env = make_env(env_cfg)
    task = tasks[0]
    run_episode(env, Spy([ROTATE]), task, task.initial, task.initializer, 0)
    assert seen == [prompt, prompt]

    from trainers.rollouts import RolloutCollector

    class Proc:  # the chat template is not what is tested here: record the messages it is given
        def apply_chat_template(self, messages, **kw):
            seen.append(messages[0]["content"][0]["text"])
            return "x"

    col = RolloutCollector(lambda: make_env(env_cfg), Proc(), None, group_size=2, max_new_tokens_per_turn=4,
                           max_completion_length=64)
    import trainers.rollouts as R

    orig = R.encode_text
    R.encode_text = lambda processor, text, images: [1, 2, 3]
    try:
        col._start(env, env.reset(seed=0)[0])
    finally:
        R.encode_text = orig
    assert seen[-1] == prompt


def test_data_config_max_image_turns_is_the_envs_image_history():
    from expert.data_config import DataConfig

    assert DataConfig(max_image_turns=3).validate().env.image_history == 3
    with pytest.raises(ConfigError, match="max_image_turns: 3 contradicts env.image_history: 2"):
        DataConfig(max_image_turns=3, env=EnvConfig(image_history=2)).validate()


def test_point_radius_sets_the_splat_size(tasks):
    """``point_radius`` reaches the renderer, and a 1 cm splat covers more of the ortho view than the default."""
    kw = dict(tasks=tasks[:1], image_size=S, overlay_asset=False, overlay_gizmo=False, captions=False,
              ortho_axes=["z"], cloud="target", cloud_color=(255, 255, 255))
    small, big = GizmoPlacementEnv(**kw), GizmoPlacementEnv(point_radius=0.01, **kw)
    a, _ = small.reset(seed=0)
    b, _ = big.reset(seed=0)
    assert big._renderer.point_radius == 0.01 and small._renderer.point_radius < 0.005
    white = lambda im: int(np.all(im == 255, axis=-1).sum())  # noqa: E731
    assert white(b["images"][2]) > 1.5 * white(a["images"][2]) > 0
    with pytest.raises(ConfigError, match=r"^env\.point_radius: expected a finite number in \(0.0, 1.0\]"):
        EnvConfig(point_radius=-1.0).validate()

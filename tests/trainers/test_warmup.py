"""trainers.warmup: the scripted warm-up set is recorded from the env that ``env:`` configures."""

from pathlib import Path

import numpy as np

from trainers.config import load_config
from trainers.sft import SFTRunConfig
from trainers.warmup import ScriptedWarmup, WarmupEnvConfig, scripted_warmup_dataset

REPO = Path(__file__).resolve().parents[2]
EASY = str(REPO / "configs" / "grpo" / "tasks_easy.yaml")


def test_demo_config_nests_the_env_options():
    warm = load_config(REPO / "configs" / "sft" / "tiny_warmup.yaml", SFTRunConfig).scripted_warmup
    assert (warm.env.task_config, warm.env.initializer, warm.env.max_turns, warm.env.image_size, warm.env.ortho) == \
        ("configs/grpo/tasks_easy.yaml", "sam3d", 3, 112, False)
    assert warm.max_edits == 2 and warm.system_prompt.startswith("Align the asset.")
    assert ScriptedWarmup().env == WarmupEnvConfig(initializer="sam3d", max_turns=3, image_size=112, ortho=False)


def test_episodes_follow_the_env_options():
    cfg = ScriptedWarmup(episodes=4, env=WarmupEnvConfig(task_config=EASY, max_turns=2, image_size=56),
                         system_prompt="Place it.", seed=1)
    ds = scripted_warmup_dataset(cfg)
    edits = [row["n_edits"] for row in ds]
    assert set(edits) == {0, 1}  # 0 .. max_turns - 1 random edits, both drawn
    for row in ds:
        msgs = row["messages"]
        assert msgs[0]["content"][0]["text"] == "Place it."
        users = [m for m in msgs if m["role"] == "user"]
        actions = [m["content"][0]["text"] for m in msgs if m["role"] == "assistant"]
        assert len(actions) == row["n_edits"] + 1 and actions[-1] == "<stop>{}</stop>"
        assert all(a.startswith("<update_pose>") for a in actions[:-1])
        assert users[0]["content"][0]["text"].startswith("Turn 1 of 2 ")  # max_turns reaches the env
        # one main view without ortho overlays: the capture and its overlay render, 56 px, on every turn
        assert len(row["images"]) == 2 * len(users)
        assert {np.asarray(im).shape for im in row["images"]} == {(56, 56, 3)}

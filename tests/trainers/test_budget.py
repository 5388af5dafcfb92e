"""trainers.budget: image tokens as the Qwen-VL image processor makes them, the worst-case episode's token count
equal to the tokenised conversation, turn texts equal to the env's, the check that refuses the issue's config
(in ``train()`` too, before anything loads), and ``--plan``."""

from __future__ import annotations

import dataclasses
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
from PIL import Image

from gizmo_gym.actions import ActionError, Stop, format_action, parse_action
from gizmo_gym.config import ConfigError, load_config
from gizmo_gym.env_config import EnvConfig
from trainers.budget import (FAMILY_TABLE, ImageSettings, check_run, episode_budget, run_limits, turn_captions,
                             worst_case_conversation)
from trainers.chat import END_OF_TURN

REPO = Path(__file__).resolve().parents[2]
QWEN25_3B = FAMILY_TABLE[("Qwen2.5-VL", "3B")][0]
ISSUE_ENV = dict(num_views=4, aux_views=0, ortho=True, image_size=448, max_turns=12)
"""The measured problem of issue 16: 11 images a turn in the default view, 12 turns, 448 px."""


def _processor_tokens(s: ImageSettings, side: int) -> int:
    """LM tokens of one ``side x side`` image through transformers' own Qwen2-VL image processor."""
    from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

    ip = Qwen2VLImageProcessorPil(patch_size=s.patch_size, merge_size=s.merge_size, temporal_patch_size=2,
                                  size={"shortest_edge": s.min_pixels, "longest_edge": s.max_pixels})
    grid = ip(images=[Image.new("RGB", (side, side), (90, 30, 200))], return_tensors="np")["image_grid_thw"][0]
    return int(grid.prod()) // s.merge_size ** 2


def test_image_tokens_are_what_the_qwen_image_processor_makes():
    from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import smart_resize  # no torchvision here

    assert QWEN25_3B.tokens(448, 448) == _processor_tokens(QWEN25_3B, 448) == 256
    transformers_default = ImageSettings(patch_size=14, merge_size=2, min_pixels=56 * 56, max_pixels=28 * 28 * 1280)
    tiny = ImageSettings(patch_size=14, merge_size=2, min_pixels=112 * 112, max_pixels=112 * 112)
    qwen3 = FAMILY_TABLE[("Qwen3-VL", "4B")][0]
    # below min_pixels (upscaled), off the 28-px grid (rounded), above max_pixels (downscaled)
    cases = [(QWEN25_3B, 40, 4), (QWEN25_3B, 450, 256), (QWEN25_3B, 3600, 16384), (transformers_default, 448, 256),
             (transformers_default, 1200, 1225), (tiny, 448, 16), (tiny, 56, 16), (qwen3, 448, 196), (qwen3, 112, 64)]
    for s, side, expected in cases:
        h, w = smart_resize(side, side, factor=s.patch_size * s.merge_size, min_pixels=s.min_pixels,
                            max_pixels=s.max_pixels)
        assert s.resized(side, side) == (h, w), (s, side)
        assert s.tokens(side, side) == _processor_tokens(s, side) == expected, (s, side)


CASES = {
    "1 view, no ortho, 112 px": (EnvConfig(num_views=1, ortho=False, image_size=112, max_turns=3), 112, [2, 8, 8]),
    "2 views + aux + ortho, 56 px, reject": (EnvConfig(num_views=2, aux_views=1, ortho=True, image_size=56, max_turns=3,
                                                       invalid_action="reject"), 56, [8, 10, 10]),
}


@pytest.mark.parametrize("name", sorted(CASES))
def test_worst_case_tokens_equal_the_tokenised_conversation(tiny_vlm_dir, name):
    from trainers.models import load_processor
    from trainers.tiny import build_processor

    env, side, images_per_turn = CASES[name]
    processor = load_processor(str(tiny_vlm_dir))
    if side != 112:  # the same tokenizer, images kept at 56 px (4 tokens each)
        processor = build_processor(processor.tokenizer, image_size=side)
    action = format_action(Stop())
    cap = len(processor.tokenizer(action, add_special_tokens=False)["input_ids"])
    b = episode_budget(env, str(tiny_vlm_dir), processor=processor, max_new_tokens_per_turn=cap)
    assert [r.images for r in b.turns] == images_per_turn
    assert b.tokens_per_image == (side // 28) ** 2 and b.text_exact

    conv = worst_case_conversation(env, b.variants, actions=[action] * len(b.turns))
    images = [Image.new("RGB", (side, side), (37 * i % 256, 90, 160)) for i in range(len(conv["images"]))]
    assert len(images) == b.image_count
    text = processor.apply_chat_template(conv["messages"], tokenize=False)
    ids = processor(text=[text], images=images, add_special_tokens=False)["input_ids"][0]
    assert b.total == len(ids)  # the SFT sequence
    prompt = processor.apply_chat_template(conv["messages"][:2], tokenize=False, add_generation_prompt=True)
    first = processor(text=[prompt], images=images[:images_per_turn[0]], add_special_tokens=False)["input_ids"][0]
    closing = len(processor.tokenizer(END_OF_TURN + "\n", add_special_tokens=False)["input_ids"])
    assert b.first_prompt == len(first)
    assert b.completion == len(ids) - closing - len(first)  # a rollout after its prompt, last turn not closed
    if env.invalid_action == "reject":  # the last turn shows permute_axis and the previous turn's rejection
        assert b.variants[-1][0] == "permute_axis" and b.variants[-1][1]


def test_turn_texts_are_the_envs_own():
    from gizmo_gym.env_config import make_env

    cfg = EnvConfig(image_size=64, num_views=2, aux_views=1, ortho=True, ortho_axes=("x", "-z"), max_turns=3,
                    invalid_action="reject")
    env = make_env(cfg)
    obs1, info1 = env.reset(seed=0)
    obs2, _, _, _, info2 = env.step("<switch_obs>permute_axis</switch_obs>")
    obs3, _, _, _, info3 = env.step("")  # rejected: permute_axis stays, the reason is shown
    task = env.unwrapped.task
    env.close()
    with pytest.raises(ActionError) as reason:
        parse_action("")
    box = tuple(int(v) for v in re.search(r"\[(\d+), (\d+), (\d+), (\d+)\]", obs1["prompt"]).groups())
    variants = [("default", None), ("permute_axis", None), ("permute_axis", str(reason.value))]
    conv = worst_case_conversation(cfg, variants, target=(task.category, task.referring_text, box))
    texts = [m["content"][0]["text"] for m in conv["messages"] if m["role"] == "user"]
    assert texts == [obs1["prompt"], obs2["prompt"], obs3["prompt"]]
    assert turn_captions(cfg) == info1["captions"] and turn_captions(cfg, "permute_axis") == info3["captions"]


def test_check_refuses_the_issue_config_and_accepts_one_that_fits(tmp_path):
    from trainers.grpo_trainer import GRPORunConfig, RolloutEnvConfig

    cfg = GRPORunConfig(model="Qwen/Qwen2.5-VL-3B-Instruct", output_dir=str(tmp_path), env=RolloutEnvConfig(**ISSUE_ENV),
                        max_new_tokens_per_turn=160, max_completion_length=32768)
    with pytest.raises(ConfigError) as e:
        check_run(cfg)
    msg = str(e.value)
    assert "\n" not in msg
    for part in ("12 turns x up to", "(14 images x 256 = 3,584 image", "160 assistant) (text estimated)",
                 "after the first prompt > max_completion_length 32,768; the whole sequence",
                 "fits the model context 128,000"):
        assert part in msg, part

    b = episode_budget(cfg.env, cfg.model, max_new_tokens_per_turn=160)
    assert [r.images for r in b.turns] == [11] + [14] * 11  # default view, then switch_obs's permute_axis view
    assert b.turns[0].image_tokens == 2816 and 12 * b.turns[0].image_tokens == 33792  # the issue's numbers
    assert not b.text_exact and b.facts.context_length == 128000
    fits = check_run(dataclasses.replace(cfg, max_completion_length=65536))
    assert fits is not None and fits.completion == b.completion and 32768 < fits.completion <= 65536
    # a model with a shorter context refuses the same episode on the context
    with pytest.raises(ConfigError, match=r"the whole sequence [\d,]+ > the model context 32,768"):
        check_run(dataclasses.replace(cfg, model="Qwen/Qwen2-VL-7B-Instruct", max_completion_length=65536))


def test_train_refuses_an_impossible_config_before_anything_loads(tiny_vlm_dir, tmp_path, monkeypatch):
    from trainers import grpo, sft
    from trainers.grpo_trainer import GRPORunConfig, RolloutEnvConfig
    from trainers.warmup import ScriptedWarmup, WarmupEnvConfig

    def reached(*args, **kwargs):
        raise AssertionError("train() went past the budget check")

    for module, name in ((grpo, "build_trainer"), (sft, "build_trainer"), (sft, "scripted_warmup_dataset")):
        monkeypatch.setattr(module, name, reached)
    g = GRPORunConfig(model=str(tiny_vlm_dir), output_dir=str(tmp_path / "g"), env=RolloutEnvConfig(**ISSUE_ENV),
                      max_new_tokens_per_turn=48, max_completion_length=2048)
    with pytest.raises(ConfigError, match=r"[\d,]+ tokens after the first prompt > max_completion_length 2,048"):
        grpo.train(g)
    with pytest.raises(AssertionError, match="went past"):  # 12 turns of 14 tiny images fit 8,000 tokens
        grpo.train(dataclasses.replace(g, max_completion_length=8000))

    def sft_cfg(max_turns, max_length):
        warm = ScriptedWarmup(env=WarmupEnvConfig(**dict(ISSUE_ENV, max_turns=max_turns)))
        return sft.SFTRunConfig(model=str(tiny_vlm_dir), dataset=str(tmp_path / "warm"), output_dir=str(tmp_path / "s"),
                                scripted_warmup=warm, max_length=max_length)

    with pytest.raises(ConfigError, match=r"the whole sequence [\d,]+ > the model context 8,192"):
        sft.train(sft_cfg(12, None))
    with pytest.raises(ConfigError, match=r"[\d,]+ tokens > max_length 2,048"):
        sft.train(sft_cfg(6, 2048))
    with pytest.raises(AssertionError, match="went past"):
        sft.train(sft_cfg(6, None))


@pytest.mark.parametrize("history, window, images", [("full", 2, [0, 0, 10, 10]), ("full", None, [4, 10, 10, 10]),
                                                     ("none", None, [4])])
def test_sft_counts_the_episodes_its_data_manifest_describes(tiny_vlm_dir, tmp_path, history, window, images):
    import json

    from trainers.sft import SFTRunConfig

    data = tmp_path / "expert"
    data.mkdir()
    env = dataclasses.asdict(EnvConfig(num_views=2, ortho=False, image_size=112, max_turns=4))
    (data / "manifest.json").write_text(json.dumps({"format": 1, "config": {"env": env, "max_image_turns": window,
                                                                            "history": history}}))
    cfg = SFTRunConfig(model=str(tiny_vlm_dir), dataset=str(data), output_dir=str(tmp_path / "out"))
    limits = run_limits(cfg)
    assert limits.env_known and (limits.env.num_views, limits.env.max_turns, limits.max_image_turns) == (2, 4, window)
    b = check_run(cfg)
    assert [r.images for r in b.turns] == images
    assert b.image_count * 16 == sum(r.image_tokens for r in b.rows)


_ROW = re.compile(r"^\s+(\d+)\s+(system|default|permute_axis)\s+" + r"\s+".join([r"([\d,]+)"] * 6) + r"\s+(\S+)$")


def test_plan_prints_every_turn_and_exits_0():
    from trainers.grpo_trainer import GRPORunConfig

    built_before = (REPO / "runs" / "tiny_vlm").exists()
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
    r = subprocess.run([sys.executable, "-m", "trainers.grpo", "--config", "configs/grpo/tiny.yaml", "--plan"],
                       cwd=REPO, capture_output=True, text=True, timeout=120, env=env)
    assert r.returncode == 0, r.stderr
    rows = [[int(v.replace(",", "")) if v[0].isdigit() else v for v in m.groups()]
            for m in map(_ROW.match, r.stdout.splitlines()) if m]
    assert [row[0] for row in rows] == [0, 1, 2, 3]  # the system prompt, then configs/grpo/tiny.yaml's 3 turns
    assert [row[1] for row in rows] == ["system", "default", "permute_axis", "permute_axis"]
    assert [row[2:4] for row in rows] == [[0, 0], [2, 32], [8, 128], [8, 128]]  # images, image tokens (16 each)
    assert [row[5] for row in rows] == [0, 48, 48, 48]  # max_new_tokens_per_turn
    totals, cumulative = [row[6] for row in rows], [row[7] for row in rows]
    assert cumulative == [sum(totals[:i + 1]) for i in range(4)]
    assert all(row[3] + row[4] + row[5] == row[6] for row in rows)  # image + text + assistant = turn total
    cfg = load_config(REPO / "configs/grpo/tiny.yaml", GRPORunConfig)
    limits = run_limits(cfg)
    b = episode_budget(limits.env, limits.model, system_prompt=cfg.system_prompt, max_new_tokens_per_turn=48)
    assert f"worst-case episode: {cumulative[-1]:,} tokens" in r.stdout and cumulative[-1] == b.rollout_total
    assert f"after it {b.completion:,}" in r.stdout and "max_completion_length 1,024" in r.stdout
    assert "-> fits" in r.stdout and "text tokens (the model's tokenizer)" in r.stdout
    assert built_before or not (REPO / "runs" / "tiny_vlm").exists()  # --plan built nothing on disk

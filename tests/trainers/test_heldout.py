"""trainers.heldout: the start pick on validation tasks, the mean ± sd over runs, the layout check of the
eval config, and the ``tiny@PX:DIR`` model spec."""

import json

import numpy as np
import pytest

from gizmo_gym.errors import ConfigError
from trainers import heldout
from trainers.evaluate import EvalConfig


def _ck(tmp_path, names):
    for n in names:
        (tmp_path / n).mkdir()
    return tmp_path


def test_sft_checkpoints_are_ordered_by_step_then_final(tmp_path):
    d = _ck(tmp_path, ["checkpoint-100", "checkpoint-50", "final", "checkpoint-x", "other"])
    assert [p.name for p in heldout.sft_checkpoints(d)] == ["checkpoint-50", "checkpoint-100", "final"]


def test_select_start_picks_the_validation_reward_nearest_the_target_on_validation_tasks(tmp_path, monkeypatch):
    d = _ck(tmp_path, ["checkpoint-50", "checkpoint-100", "checkpoint-150", "final"])
    rewards = {"checkpoint-50": 0.25, "checkpoint-100": 0.5, "checkpoint-150": 1.0, "final": 1.125}
    calls = []

    def fake_score(cfg, policy, **kw):
        calls.append((cfg.num, cfg.first_task, policy))
        return {"reward": rewards[policy.rsplit("/", 1)[1]], "valid_rate": 1.0}

    monkeypatch.setattr(heldout, "score", fake_score)
    cfg = EvalConfig(tasks="configs/tasks/skill.yaml", num=48)
    sel = heldout.InitSelection(target_reward=0.5, tasks=32, first_task=900_000)
    start, rows = heldout.select_start(d, cfg, sel)
    assert start.name == "checkpoint-100" and [r["reward"] for r in rows] == [0.25, 0.5]  # stops at the first
    start, rows = heldout.select_start(d, cfg, heldout.InitSelection(target_reward=0.9))
    assert start.name == "checkpoint-150" and len(rows) == 3
    rewards["final"] = 0.75  # nobody reaches 2.0: the best, checkpoint-150
    start, rows = heldout.select_start(d, cfg, heldout.InitSelection(target_reward=2.0))
    assert start.name == "checkpoint-150" and len(rows) == 4
    rewards["checkpoint-50"] = 1.0  # equals: the earliest
    start, _ = heldout.select_start(d, cfg, heldout.InitSelection(target_reward=2.0))
    assert start.name == "checkpoint-50"
    assert {(n, f) for n, f, _ in calls} == {(32, 900_000)}  # validation tasks only, never the test tasks
    rewards.update({"checkpoint-50": 0.25, "final": 1.125})
    start, _ = heldout.select_start(d, cfg, heldout.InitSelection(target_reward=1.125))
    assert start.name == "final"
    with pytest.raises(ConfigError, match="no checkpoint"):
        heldout.select_start(tmp_path / "checkpoint-50", cfg, sel)


def _run(tmp_path, name, rewards):
    d = tmp_path / name / "heldout"
    d.mkdir(parents=True)
    rows = [{"name": n, "reward": r} for n, r in zip(heldout.ROWS, rewards)]
    (d / "table.json").write_text(json.dumps({"rows": rows}))
    return d.parent


def test_combine_runs_gives_mean_and_sample_sd_per_row_and_the_gains(tmp_path):
    runs = [_run(tmp_path, "a", [0.0, 0.1, 0.6, 0.55, 1.0, 0.5]), _run(tmp_path, "b", [0.0, 0.2, 0.7, 0.5, 0.9, 0.6]),
            _run(tmp_path, "c", [0.0, 0.0, 0.5, 0.6, 1.1, 0.55])]
    text, stats = heldout.combine_runs(runs)
    final = np.array([1.0, 0.9, 1.1])
    assert stats["final"]["mean"] == pytest.approx(final.mean(), abs=1e-12)
    assert stats["final"]["sd"] == pytest.approx(final.std(ddof=1), abs=1e-12)
    gain = final - np.array([0.6, 0.7, 0.5])
    assert stats["final - start"]["runs"] == pytest.approx(list(gain), abs=1e-12)
    assert stats["final - blanked"]["mean"] == pytest.approx((final - [0.5, 0.6, 0.55]).mean(), abs=1e-12)
    assert "| final | 1.000 ± 0.100 |" in text
    with pytest.raises(ConfigError, match="combine: .*table.json: missing"):
        heldout.combine_runs([tmp_path / "nothing"])


def test_grpo_refuses_an_eval_config_with_another_observation_layout(tmp_path):
    from trainers.config import load_config
    from trainers.grpo import _eval_config
    from trainers.grpo_trainer import GRPORunConfig

    cfg = load_config("configs/grpo/skill.yaml", GRPORunConfig)
    assert _eval_config(cfg).num == 48  # the shipped pair agrees
    ev = tmp_path / "eval.yaml"
    ev.write_text(open("configs/eval/skill.yaml").read().replace("image_size: 56", "image_size: 64")
                  .replace("cloud_color: [255, 255, 255]", "cloud_color: null"))
    bad = type(cfg)(**{**cfg.__dict__, "eval_config": str(ev)})
    with pytest.raises(ConfigError, match=r"env\.cloud_color: None vs \[255, 255, 255\]; env\.image_size: 64 vs 56"):
        _eval_config(bad)


def test_init_select_needs_an_eval_config():
    from trainers.grpo_trainer import GRPORunConfig

    with pytest.raises(ConfigError, match="init_select: needs eval_config"):
        GRPORunConfig(model="m", output_dir="o", init_select=heldout.InitSelection(target_reward=0.8))
    with pytest.raises(ConfigError, match="init_select.tasks"):
        GRPORunConfig(model="m", output_dir="o", eval_config="e", init_select=heldout.InitSelection(0.8, tasks=0))


def test_tiny_specs_name_the_image_size(tmp_path):
    from trainers.models import parse_tiny, resolve_model_path

    assert parse_tiny("tiny:runs/a") == ("runs/a", 112) and parse_tiny("tiny@28:runs/b") == ("runs/b", 28)
    assert parse_tiny("Qwen/Qwen2.5-VL-3B-Instruct") is None
    with pytest.raises(ValueError, match="multiple of 28"):
        parse_tiny("tiny@30:runs/b")
    resolve_model_path(f"tiny@28:{tmp_path}/m")
    from trainers.models import load_processor
    from PIL import Image

    grid = load_processor(f"tiny@28:{tmp_path}/m").image_processor(images=[Image.new("RGB", (56, 56))])["image_grid_thw"]
    assert grid.tolist() == [[1, 2, 2]]  # 4 patches = 1 LM token after the 2x2 merge
    with pytest.raises(ValueError, match="built for 28-px images"):
        resolve_model_path(f"tiny:{tmp_path}/m")

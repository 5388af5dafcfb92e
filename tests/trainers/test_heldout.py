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


def _weights_ck(d, seed, files=("model.safetensors",)):
    import torch
    from safetensors.torch import save_file

    d.mkdir(parents=True)
    g = torch.Generator().manual_seed(seed)
    for f in files:
        save_file({"w": torch.randn(3, 4, generator=g), "b": torch.randn(5, generator=g).to(torch.bfloat16),
                   "ids": torch.tensor([seed, 7])}, d / f)
    (d / "config.json").write_text(json.dumps({"seed": seed}))
    (d / "optimizer.pt").write_text("state")
    return d


def test_interpolated_checkpoint_is_the_weighted_sum_with_bs_files(tmp_path):
    import torch
    from safetensors.torch import load_file

    a = _weights_ck(tmp_path / "sft" / "checkpoint-10", 1)
    b = _weights_ck(tmp_path / "sft" / "checkpoint-20", 2)
    (tmp_path / "sft" / "data_layout.json").write_text('{"layout": {"image_size": 56}}')
    out = heldout.interpolate_checkpoints(a, b, 0.25, tmp_path / "start" / "p")
    ta, tb, got = (load_file(p / "model.safetensors") for p in (a, b, out))
    assert torch.allclose(got["w"], 0.75 * ta["w"] + 0.25 * tb["w"], atol=1e-6, rtol=0)  # float32: 1e-6
    expected_b = (0.75 * ta["b"].double() + 0.25 * tb["b"].double()).to(torch.bfloat16)
    assert got["b"].dtype == torch.bfloat16 and torch.equal(got["b"], expected_b)
    assert torch.equal(got["ids"], tb["ids"])  # integer tensors are b's
    assert json.loads((out / "config.json").read_text()) == {"seed": 2} and not (out / "optimizer.pt").exists()
    assert (out / "data_layout.json").read_text() == '{"layout": {"image_size": 56}}'  # trainers.layout finds it
    (a / "model.safetensors").unlink()
    with pytest.raises(ConfigError, match=r"checkpoint-10 holds no model\*\.safetensors \(full weights needed"):
        heldout.interpolate_checkpoints(a, b, 0.5, tmp_path / "start" / "q")


def test_bisection_starts_from_the_point_nearest_the_target_between_the_checkpoints(tmp_path, monkeypatch):
    d = tmp_path / "sft"
    _weights_ck(d / "checkpoint-10", 1), _weights_ck(d / "checkpoint-20", 2), _weights_ck(d / "checkpoint-30", 3)
    calls = []

    def fake_score(cfg, policy, **kw):  # the skill appears between checkpoint-10 and -20: 0.5 -> 1.125 over a
        calls.append((cfg.num, cfg.first_task))
        name = policy.rsplit("/", 1)[1]
        if name.startswith("alpha-"):
            a = float(name[len("alpha-"):])
            return {"reward": 0.5 + 0.625 * min(max(4 * (a - 0.2), 0.0), 1.0), "valid_rate": 1.0}
        return {"reward": {"checkpoint-10": 0.5, "checkpoint-20": 1.125, "checkpoint-30": 1.125}[name],
                "valid_rate": 1.0}

    monkeypatch.setattr(heldout, "score", fake_score)
    cfg = EvalConfig(tasks="configs/tasks/skill.yaml", num=48)
    sel = heldout.InitSelection(target_reward=0.8, tasks=32, bisect_steps=6)
    start, rows = heldout.select_start(d, cfg, sel, work_dir=tmp_path / "start")
    # a = 0.5 (1.125), 0.25 (0.625), 0.375 (0.9375), 0.3125 (0.78125), 0.34375 (0.859), 0.328125 (0.820)
    assert [r.get("alpha") for r in rows] == [None, None, 0.5, 0.25, 0.375, 0.3125, 0.34375, 0.328125]
    assert start == tmp_path / "start" / "alpha-0.312500" and start.is_dir()
    assert [p.name for p in (tmp_path / "start").iterdir()] == ["alpha-0.312500"]  # the others are removed
    assert set(calls) == {(32, 900_000)} and rows[-1]["between"] == [str(d / "checkpoint-10"), str(d / "checkpoint-20")]
    # without bisection, or when the first checkpoint already reaches the target, a saved checkpoint is the start
    assert heldout.select_start(d, cfg, heldout.InitSelection(0.8, tasks=32))[0] == d / "checkpoint-20"
    assert heldout.select_start(d, cfg, heldout.InitSelection(0.4, tasks=32, bisect_steps=6),
                                work_dir=tmp_path / "s2")[0] == d / "checkpoint-10"
    with pytest.raises(ConfigError, match=r"init_select\.bisect_steps: expected an integer"):
        heldout.InitSelection(0.8, bisect_steps=-1).validate()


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

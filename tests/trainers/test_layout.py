"""One observation layout from data to RL (trainers.layout): SFT records its data's layout, GRPO refuses a start
whose data showed another one."""

import json
import warnings

import pytest

from gizmo_gym.env_config import EnvConfig
from gizmo_gym.errors import ConfigError
from trainers.layout import LAYOUT_FILE, check_start_layout, data_layout, write_data_layout
from trainers.sft import SFTRunConfig

ENV = EnvConfig(image_size=32, max_turns=2, ortho_axes=("z",), cloud_color=(255, 255, 255), system_prompt="Place it.")


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    from expert.generate import DataConfig, generate

    out = tmp_path_factory.mktemp("data") / "set"
    generate(DataConfig(env=ENV, num=2, inject=False, shard_size=2), out, progress=False)
    return out


def test_the_data_layout_is_the_data_configs_and_sft_writes_it(data, tmp_path):
    cfg = SFTRunConfig(model="m", dataset=str(data), output_dir=str(tmp_path / "sft"))
    layout, source = data_layout(cfg)
    assert layout == ENV.layout() and source.endswith("manifest.json")
    assert layout["ortho_axes"] == ["+z"] and layout["system_prompt"] == "Place it." and "task_config" not in layout
    p = write_data_layout(cfg, cfg.output_dir)
    assert json.loads(p.read_text())["layout"] == ENV.layout()
    # a manifest written before the layout key: the fingerprint's env gives the same layout
    man = json.loads((data / "manifest.json").read_text())
    man.pop("layout")
    old = tmp_path / "old"
    old.mkdir()
    (old / "manifest.json").write_text(json.dumps(man))
    assert data_layout(SFTRunConfig(model="m", dataset=str(old), output_dir="o"))[0] == ENV.layout()
    assert data_layout(SFTRunConfig(model="m", dataset=str(tmp_path / "none"), output_dir="o"))[0] is None


def test_grpo_start_with_another_layout_is_refused_or_warned(data, tmp_path):
    sft = tmp_path / "sft"
    write_data_layout(SFTRunConfig(model="m", dataset=str(data), output_dir=str(sft)), sft)
    (sft / "checkpoint-50").mkdir()
    assert check_start_layout(ENV, sft / "checkpoint-50") == ENV.layout()  # the SFT run's file, one level up
    other = ENV.replace(image_size=48, num_views=2)
    with pytest.raises(ConfigError, match=r"env\.image_size: 32 \(data\) vs 48 \(env\); env\.num_views: 1 \(data\) vs 2"):
        check_start_layout(other, sft / "checkpoint-50")
    with pytest.warns(UserWarning, match="env.image_size"):
        check_start_layout(other, sft / "checkpoint-50", allow_mismatch=True)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert check_start_layout(other, tmp_path / "hub-model") is None  # nothing recorded: nothing to check
    # the task source is not part of the layout
    assert check_start_layout(ENV.replace(task_config="configs/tasks/skill.yaml", exclude_symmetric=True), sft) == ENV.layout()


def test_grpo_train_checks_the_start_before_loading_it(data, tmp_path, monkeypatch):
    import trainers.grpo as G
    from trainers.grpo_trainer import GRPORunConfig, RolloutEnvConfig

    start = tmp_path / "sft" / "final"
    start.mkdir(parents=True)
    write_data_layout(SFTRunConfig(model="m", dataset=str(data), output_dir="o"), start)
    monkeypatch.setattr(G, "check_run", lambda *a, **k: None, raising=False)
    import trainers.budget as B

    monkeypatch.setattr(B, "check_run", lambda *a, **k: None)
    monkeypatch.setattr(G, "build_trainer", lambda *a, **k: pytest.fail("went past the layout check"))
    cfg = GRPORunConfig(model=str(start), output_dir=str(tmp_path / "g"), env=RolloutEnvConfig(image_size=48))
    with pytest.raises(ConfigError, match="image_size: 32 \\(data\\) vs 48 \\(env\\)"):
        G.train(cfg)


@pytest.mark.parametrize("data, grpo, ev", [
    ("configs/data/default.yaml", "configs/grpo/qwen2_5_vl_3b.yaml", None),
    ("configs/data/skill.yaml", "configs/grpo/skill.yaml", "configs/eval/skill.yaml"),
])
def test_shipped_recipes_use_one_layout_from_data_to_rl(data, grpo, ev):
    """The data a recipe's SFT trains on shows the policy what its GRPO rollouts (and its evaluation) show."""
    from expert.data_config import DataConfig
    from trainers.config import load_config
    from trainers.evaluate import EvalConfig
    from trainers.grpo_trainer import GRPORunConfig

    layout = load_config(data, DataConfig).validate().env.layout()
    assert load_config(grpo, GRPORunConfig).env.layout() == layout
    if ev is not None:
        assert load_config(ev, EvalConfig).validate().env.layout() == layout

"""The trainer teaches a skill that needs the images (docs/training.md "A skill from pixels"): a reduced run of
``configs/grpo/skill.yaml`` — expert data, SFT, a partially skilled start found on validation tasks, GRPO,
held-out table — in which GRPO raises its partial start, and the final policy beats noop and its own blind
control on held-out tasks.

The start is the demo's: the tiny model's SFT goes from sign-blind to skilled between two saved checkpoints, and
the bisection of ``init_select`` finds the point between them whose validation reward is nearest 0.85."""

import json
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[2]


def _yaml(path: Path, base: str, **changes) -> Path:
    data = yaml.safe_load((ROOT / base).read_text())
    data.update(changes)
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


@pytest.mark.slow
def test_the_chain_learns_an_image_dependent_skill_that_grpo_keeps(tmp_path, monkeypatch):
    from trainers import grpo
    from trainers.common import apply_overrides
    from trainers.config import load_config
    from trainers.grpo_trainer import GRPORunConfig

    monkeypatch.chdir(ROOT)  # the configs name files relative to the repository root
    data = _yaml(tmp_path / "data.yaml", "configs/data/skill.yaml")  # the demo's 600 conversations
    sft = _yaml(tmp_path / "sft.yaml", "configs/sft/skill.yaml", model=f"tiny@28:{tmp_path}/tiny",
                dataset=str(tmp_path / "expert"), data_config=str(data), output_dir=str(tmp_path / "sft"))
    ev = _yaml(tmp_path / "eval.yaml", "configs/eval/skill.yaml", num=32, report_samples=0)
    cfg = apply_overrides(load_config(ROOT / "configs/grpo/skill.yaml", GRPORunConfig), [
        f"model={tmp_path}/sft/final", f"init_sft_config={sft}", f"eval_config={ev}", f"output_dir={tmp_path}/grpo",
        "iterations=6", "curve_every=2"])  # the demo's start pick (48 validation tasks), 6 GRPO iterations
    summary = grpo.train(cfg)

    table = json.loads((tmp_path / "grpo" / "heldout" / "table.json").read_text())
    by = {r["name"]: r for r in table["rows"]}
    assert {r["n"] for r in table["rows"]} == {32}
    start, final = by["start"]["reward"], by["final"]["reward"]
    picked = next(r for r in table["selection"] if r["checkpoint"] == summary["heldout"]["start"])
    assert "alpha" in picked and abs(picked["reward"] - 0.85) < 0.15  # a bisection point, partial on validation
    assert start <= 1.125 - 0.1  # ... and on the test tasks: something left for GRPO to add
    assert start > by["start, images blanked"]["reward"] + 0.2  # SFT taught a decision that needs the images
    assert final >= start + 0.1  # GRPO raises the partial start ...
    assert final > by["final, images blanked"]["reward"] + 0.2  # ... through the images
    assert final > by["noop"]["reward"] + 0.3 and final > by["random"]["reward"] + 0.3
    assert (tmp_path / "grpo" / "heldout" / "curve.png").stat().st_size > 1000
    assert summary["heldout"]["start"] != str(tmp_path / "sft" / "final")  # a checkpoint picked on validation tasks

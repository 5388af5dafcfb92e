"""Every shipped file under ``configs/`` loads with the dataclass of its folder, so a stale key fails here.

The class is chosen by folder (``configs/data`` -> ``DataConfig``, ...); the two task-generation configs kept
next to the runs that use them and the DeepSpeed JSON are listed by name. Each config is read the way its
entry point reads it (``from_yaml`` where the class has one, else ``gizmo_gym.config.load_config``), every
``validate()`` in it is run, and every value the file sets must be the value loaded (a key that a nested
default silently replaced would differ). Paths to other configs (``configs/...``) must exist.
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import re
from pathlib import Path

import pytest
import yaml

from gizmo_gym.config import load_config, to_dict

REPO = Path(__file__).resolve().parents[1]
CONFIGS = REPO / "configs"

CLASS_BY_FOLDER = {
    "data": "expert.data_config:DataConfig",
    "sft": "trainers.sft:SFTRunConfig",
    "grpo": "trainers.grpo_trainer:GRPORunConfig",
    "eval": "trainers.evaluate:EvalConfig",
    "tasks": "gizmo_gym.tasks.generate:TaskGenConfig",
    "upstream": "upstream.config:RunConfig",
}
TASK_GENERATION = "gizmo_gym.tasks.generate:TaskGenConfig"
CLASS_BY_FILE = {
    "eval/tiny_tasks.yaml": TASK_GENERATION,  # tasks of tests/eval (TaskGenConfig.from_yaml there)
    "grpo/tasks_easy.yaml": TASK_GENERATION,  # env.task_config of configs/grpo/tiny.yaml, configs/sft/tiny_warmup.yaml
}
DEEPSPEED_FILES = {"sft/ds_zero2.json"}  # the `deepspeed:` file of an SFT run, read by DeepSpeed itself

FILES = sorted(p.relative_to(CONFIGS).as_posix() for p in CONFIGS.rglob("*") if p.is_file())


def _class_for(rel: str):
    spec = CLASS_BY_FILE.get(rel) or CLASS_BY_FOLDER.get(rel.split("/")[0])
    assert spec is not None, f"configs/{rel}: no config class for this folder; add it to tests/test_configs_load.py"
    module, name = spec.split(":")
    return getattr(importlib.import_module(module), name)


def _validate_all(obj) -> None:
    """Run ``validate()`` on ``obj`` and on every dataclass nested in it."""
    if hasattr(obj, "validate"):
        obj.validate()
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if dataclasses.is_dataclass(value):
            _validate_all(value)


def _leaves(data: dict, prefix: tuple = ()):
    for key, value in data.items():
        if isinstance(value, dict) and value:
            yield from _leaves(value, prefix + (key,))
        else:
            yield prefix + (key,), value


def _plain(value):
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    return value


@pytest.mark.parametrize("rel", [f for f in FILES if f not in DEEPSPEED_FILES])
def test_shipped_config_loads_with_its_class(rel, monkeypatch):
    monkeypatch.chdir(REPO)  # configs name other files relative to the repository root
    path = Path("configs") / rel
    cls = _class_for(rel)
    cfg = cls.from_yaml(path) if hasattr(cls, "from_yaml") else load_config(path, cls)
    assert type(cfg) is cls
    _validate_all(cfg)

    loaded = to_dict(cfg)
    raw = yaml.safe_load(path.read_text()) or {}
    for keys, value in _leaves(raw):
        got = loaded
        for k in keys:
            got = got[k]
        want = float(value) if isinstance(got, float) and isinstance(value, str) else value  # "1e-4"
        assert _plain(got) == _plain(want), f"{path}: {'.'.join(keys)} is {value!r} in the file, {got!r} loaded"
        if isinstance(value, str) and value.startswith("configs/"):
            assert (REPO / value).is_file(), f"{path}: {'.'.join(keys)} names {value}, which does not exist"


@pytest.mark.parametrize("rel", sorted(DEEPSPEED_FILES))
def test_shipped_deepspeed_config_is_the_zero_stage_its_name_says(rel):
    data = json.loads((CONFIGS / rel).read_text())
    stage = int(re.search(r"zero(\d)", rel).group(1))
    assert data["zero_optimization"]["stage"] == stage

"""The one typed YAML loader (gizmo_gym.config): nested defaults, errors that name the file and the field."""

from __future__ import annotations

from dataclasses import dataclass, field

import pytest

from gizmo_gym.config import load_config
from gizmo_gym.env_config import EnvConfig
from gizmo_gym.errors import ConfigError


@dataclass
class Run:
    env: EnvConfig = field(default_factory=lambda: EnvConfig(image_size=64, ortho=False))
    steps: int = 1
    lr: float = 1e-3


def test_a_partial_nested_mapping_keeps_the_fields_own_defaults(tmp_path):
    p = tmp_path / "run.yaml"
    p.write_text("env:\n  max_turns: 3\nlr: 2e-4\n")
    run = load_config(p, Run)
    assert run.env == EnvConfig(image_size=64, ortho=False, max_turns=3)
    assert run.lr == 2e-4 and run.steps == 1  # "2e-4" is a string to YAML 1.1; the loader reads it as a float
    p.write_text("steps: 5\n")
    assert load_config(p, Run).env == EnvConfig(image_size=64, ortho=False)


@pytest.mark.parametrize("text, message", [
    ("stepz: 2\n", "unknown config key(s) stepz"),
    ("steps: two\n", "steps: expected int, got 'two'"),
    ("env:\n  imagesize: 3\n", "unknown config key(s) env.imagesize"),
    ("env: 5\n", "env: expected a mapping"),
    ("- 1\n", "expected a mapping at the top level"),
])
def test_errors_name_the_file_and_the_field(tmp_path, text, message):
    p = tmp_path / "bad.yaml"
    p.write_text(text)
    with pytest.raises(ConfigError) as e:
        load_config(p, Run)
    assert str(e.value).startswith(f"{p}: ") and message in str(e.value)
    assert isinstance(e.value, ValueError)


def test_a_missing_file_is_a_config_error(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "nope.yaml", Run)

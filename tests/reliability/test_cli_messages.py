"""Command-line usage errors are one line that names the flag once."""

import argparse

import pytest

from gizmo_gym.errors import ConfigError
from gizmo_gym.sharding import Shard, parse_shard, shard_arg


@pytest.mark.parametrize("value, problem", [
    ("2/2", "expected I/N with N >= 1 and 0 <= I < N, got '2/2'"),
    ("a/b", "expected I/N (two integers, e.g. 0/4), got 'a/b'"),
    ("1/2/3", "expected I/N (two integers, e.g. 0/4), got '1/2/3'"),
])
def test_a_bad_shard_flag_names_the_flag_once(capsys, value, problem):
    p = argparse.ArgumentParser(prog="job")
    p.add_argument("--shard", type=shard_arg, default=Shard(0, 1))
    with pytest.raises(SystemExit) as e:
        p.parse_args(["--shard", value])
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert e.value.code == 2 and err == f"job: error: argument --shard: {problem}"
    # the config path names its field the same way
    with pytest.raises(ConfigError, match="^" + "shard: " + problem.replace("(", r"\(").replace(")", r"\)") + "$"):
        parse_shard(value)
    assert p.parse_args(["--shard", "1/3"]).shard == Shard(1, 3) and p.parse_args([]).shard == Shard(0, 1)
    assert shard_arg("") == parse_shard(None) == Shard(0, 1)

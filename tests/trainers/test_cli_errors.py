"""The trainers' command lines turn user errors into one usage line and exit 2 (no traceback)."""

from __future__ import annotations

from pathlib import Path

import pytest

from trainers import grpo, sft

REPO = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("main, argv, message", [
    (grpo.main, ["--config", str(REPO / "configs/grpo/tiny.yaml"), "--set", "num_generations=1"],
     "num_generations must be >= 2"),
    (sft.main, ["--config", "/nonexistent/run.yaml"], "config file /nonexistent/run.yaml does not exist"),
    (sft.main, ["--config", str(REPO / "configs/sft/tiny.yaml"), "--set", "bogus=1"], "unknown config key(s) bogus"),
    (sft.main, ["--config", str(REPO / "configs/sft/tiny.yaml"), "--set", "max_steps"], "is not KEY=VALUE"),
])
def test_user_errors_are_one_line_and_exit_2(main, argv, message, capsys):
    with pytest.raises(SystemExit) as e:
        main(argv)
    err = capsys.readouterr().err
    assert e.value.code == 2 and message in err and "Traceback" not in err
    assert len([line for line in err.splitlines() if line.strip()]) == 2  # argparse's usage line + the error

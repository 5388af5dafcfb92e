"""CLI: worker-count invariance (byte-identical files), resume, shards, stats."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from gizmo_gym.tasks.__main__ import main

ROOT = Path(__file__).resolve().parents[2]
TINY = str(ROOT / "configs" / "tasks" / "tiny.yaml")


def test_generate_resume_shard_and_stats(tmp_path, capsys):
    a, b = tmp_path / "a", tmp_path / "b"
    assert main(["generate", "--config", TINY, "--num", "4", "--out", str(a), "--workers", "1", "--no-progress"]) == 0
    files = sorted(p.name for p in a.glob("*.task.npz"))
    assert files == [f"tiny-{i:07d}.task.npz" for i in range(4)]
    # shards 0/2 and 1/2 together give the same files (blocks of targets_per_scene = 2 seeds: shard I owns block b
    # when b % 2 == I)
    for shard, owned in (("0/2", [0, 1]), ("1/2", [0, 1, 2, 3])):
        assert main(["generate", "--config", TINY, "--num", "4", "--out", str(b), "--workers", "1", "--shard", shard, "--no-progress"]) == 0
        assert sorted(p.name for p in b.glob("*.task.npz")) == [f"tiny-{i:07d}.task.npz" for i in owned]
    for name in files:
        assert (a / name).read_bytes() == (b / name).read_bytes()
    # resume: nothing left to do
    capsys.readouterr()
    assert main(["generate", "--config", TINY, "--num", "4", "--out", str(a), "--workers", "1", "--no-progress"]) == 0
    assert "0 of 4 tasks to do" in capsys.readouterr().err
    assert main(["stats", str(a), "--json", str(tmp_path / "s.json")]) == 0
    out = capsys.readouterr().out
    assert "| boxer |" in out and "| any6d |" in out
    stats = json.loads((tmp_path / "s.json").read_text())
    assert stats["num_tasks"] == 4 and set(stats["initializers"]) == {"random", "boxer", "any6d", "sam3d"}


def test_other_config_in_the_same_dir_is_refused(tmp_path, capsys):
    a = tmp_path / "a"
    assert main(["generate", "--config", TINY, "--num", "1", "--out", str(a), "--workers", "1", "--no-progress"]) == 0
    other = tmp_path / "o.yaml"
    other.write_text(Path(TINY).read_text().replace("num_frames: 10", "num_frames: 11"))
    assert main(["generate", "--config", str(other), "--num", "1", "--out", str(a), "--workers", "1", "--no-progress"]) == 2
    assert "another config" in capsys.readouterr().err
    capsys.readouterr()
    for bad in ("3/2", "x/2"):  # one line naming the flag, nothing generated
        fresh = tmp_path / f"shard{bad[0]}"
        assert main(["generate", "--config", TINY, "--num", "1", "--out", str(fresh), "--shard", bad]) == 2
        err = capsys.readouterr().err
        assert err.startswith("error: --shard: expected I/N") and err.count("\n") == 1 and repr(bad) in err
        assert not fresh.exists()


@pytest.mark.slow
def test_two_workers_give_identical_files(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    for out, w in ((a, "1"), (b, "2")):
        subprocess.run([sys.executable, "-m", "gizmo_gym.tasks", "generate", "--config", TINY, "--num", "4", "--out", str(out),
                        "--workers", w, "--no-progress"], check=True, cwd=ROOT)
    for p in a.glob("*.task.npz"):
        assert p.read_bytes() == (b / p.name).read_bytes()

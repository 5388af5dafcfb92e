"""Resuming ``python -m expert.generate`` over an existing --out: fingerprint checks, growing --num, shard
checks, temporary files of dead and live writers, and a SIGKILL in the middle of a run."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from expert.generate import DataConfig, generate, load_conversations, main
from expert.manifest import DatasetError, fingerprint, fingerprint_diff
from gizmo_gym.env_config import EnvConfig

ROOT = Path(__file__).resolve().parents[2]
CONFIG = "seed: 3\nshard_size: 2\ninject_prob: 0.9\nenv:\n  image_size: 32\n"
NUM = 6


def cli(conf, out, *args):
    return main(["--config", str(conf), "--out", str(out), "--no-progress", *args])


def rows(out):
    """Every row of the set with its image bytes (not decoded), as plain data."""
    import datasets as D

    ds = load_conversations(out, checksum=True)
    return ds.cast_column("images", D.List(D.Image(decode=False))).to_list()


def shard_bytes(out):
    return {p.name: p.read_bytes() for p in sorted((Path(out) / "data").glob("shard-*.parquet"))}


def run_py(code: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, stdout=subprocess.PIPE, text=True)


def writer_temp(out, live: bool):
    """A writer's temporary directory holding a 0-byte shard, as a killed (``live=False``) or running writer leaves it."""
    code = (f"from expert.writer import new_temp_dir; d = new_temp_dir({str(out)!r}); "
            f"(d / 'shard-00001.parquet.1.x.tmp').touch(); print(d, flush=True)")
    proc = run_py(code + ("; import time; time.sleep(120)" if live else ""))
    path = Path(proc.stdout.readline().strip())
    if not live:
        proc.wait()
    return proc, path


@pytest.fixture(scope="module")
def conf(tmp_path_factory):
    p = tmp_path_factory.mktemp("cfg") / "data.yaml"
    p.write_text(CONFIG)
    return p


@pytest.fixture(scope="module")
def uninterrupted(conf, tmp_path_factory):
    """The set of one run that nobody interrupted: its directory, rows and shard bytes."""
    out = tmp_path_factory.mktemp("whole") / "o"
    assert cli(conf, out, "--num", str(NUM)) == 0
    return out, rows(out), shard_bytes(out)


def test_sigkill_mid_run_then_resume_gives_the_uninterrupted_set(conf, uninterrupted, tmp_path):
    import datasets as D

    out = tmp_path / "o"
    proc = subprocess.Popen([sys.executable, "-m", "expert.generate", "--config", str(conf), "--num", str(NUM),
                             "--out", str(out), "--no-progress"], cwd=ROOT, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, env={**os.environ, "OPENBLAS_NUM_THREADS": "1"})
    try:
        deadline = time.monotonic() + 300  # a safety net only; the kill follows the first finished shard
        while not list((out / "data").glob("shard-*.parquet")) and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        assert proc.poll() is None, "the run ended before it could be killed"
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.kill()
        proc.wait()
    finished = sorted(p.name for p in (out / "data").glob("shard-*.parquet"))
    assert 1 <= len(finished) < NUM // 2
    # right after the kill, the set loads as it stands: whatever the kill left lies where datasets does not look
    partial = D.load_dataset("parquet", data_dir=str(out / "data"), split="train")
    assert partial["index"] == list(range(2 * len(finished)))
    assert cli(conf, out, "--num", str(NUM)) == 0
    assert rows(out) == uninterrupted[1]
    assert shard_bytes(out) == uninterrupted[2]
    assert not list((out / ".tmp").iterdir())


KILL_IN_SECOND_WRITE = """
import os, signal, sys
import datasets
write, calls = datasets.Dataset.to_parquet, []
def killed_in_the_second_write(self, path, *args, **kwargs):
    calls.append(path)
    if len(calls) == 2:
        open(path, "wb").close()  # the write has begun: an empty file, then SIGKILL
        os.kill(os.getpid(), signal.SIGKILL)
    return write(self, path, *args, **kwargs)
datasets.Dataset.to_parquet = killed_in_the_second_write
from expert.generate import main
main(sys.argv[1:])
"""


def test_sigkill_during_a_shard_write_leaves_nothing_where_datasets_looks(conf, uninterrupted, tmp_path):
    import datasets as D

    out = tmp_path / "o"
    args = ["--config", str(conf), "--num", "4", "--out", str(out), "--no-progress"]
    proc = subprocess.run([sys.executable, "-c", KILL_IN_SECOND_WRITE, *args], cwd=ROOT, capture_output=True)
    assert proc.returncode == -signal.SIGKILL
    assert sorted(p.name for p in (out / "data").iterdir()) == ["shard-00000.parquet"]
    assert [p.stat().st_size for p in (out / ".tmp").rglob("*.tmp")] == [0]  # the empty file, out of the way
    assert D.load_dataset("parquet", data_dir=str(out / "data"), split="train")["index"] == [0, 1]
    assert main(args) == 0
    assert rows(out) == uninterrupted[1][:4] and not list((out / ".tmp").iterdir())
    assert shard_bytes(out) == {k: v for k, v in uninterrupted[2].items() if k in ("shard-00000.parquet", "shard-00001.parquet")}


def test_growing_num_writes_exactly_the_missing_conversations(conf, uninterrupted, tmp_path, capsys):
    out = tmp_path / "o"
    assert cli(conf, out, "--num", "3") == 0  # shards 0: conversations 0-1, 1: conversation 2 only
    assert [r["index"] for r in rows(out)] == [0, 1, 2]
    capsys.readouterr()
    assert cli(conf, out, "--num", str(NUM)) == 0
    assert "shard-00001.parquet: holds conversations 2..2, --num 6 needs 2..3; regenerating it" in capsys.readouterr().err
    man = json.loads((out / "manifest.json").read_text())
    assert (man["shards_written_now"], man["conversations_now"], man["conversations"]) == (2, 4, NUM)
    assert rows(out) == uninterrupted[1] and shard_bytes(out) == uninterrupted[2]


def test_a_set_written_before_an_env_option_existed_still_extends(conf, uninterrupted, tmp_path, capsys):
    """A manifest without the env options added later (here captions, cloud, system_prompt) reads them at their
    defaults: the set extends to the same rows as an uninterrupted run; a recorded non-default still refuses."""
    out = tmp_path / "o"
    assert cli(conf, out, "--num", "3") == 0
    path = out / "manifest.json"
    man = json.loads(path.read_text())
    env = man["fingerprint"]["config"]["env"]
    for k in ("captions", "cloud", "system_prompt"):
        del env[k]
    path.write_text(json.dumps(man))
    assert cli(conf, out, "--num", str(NUM)) == 0
    assert rows(out) == uninterrupted[1]
    man = json.loads(path.read_text())
    man["fingerprint"]["config"]["env"]["captions"] = False
    path.write_text(json.dumps(man))
    capsys.readouterr()
    with pytest.raises(SystemExit):
        cli(conf, out, "--num", str(NUM + 1))
    assert "config.env.captions: False -> True" in capsys.readouterr().err


def test_another_seed_or_env_over_a_set_is_refused_naming_the_fields(conf, uninterrupted, tmp_path, capsys):
    out = tmp_path / "o"
    shutil.copytree(uninterrupted[0], out)
    other = tmp_path / "other.yaml"
    other.write_text(CONFIG.replace("seed: 3", "seed: 4").replace("image_size: 32", "image_size: 48"))
    with pytest.raises(SystemExit) as exit_:
        cli(other, out, "--num", "2")
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and err.count("\n") == 1 and "Traceback" not in err
    assert (f"{out}: holds a set written with a different config or generator (config.env.image_size: 32 -> 48; "
            "config.seed: 3 -> 4); write to a new --out, or pass --overwrite") in err
    assert shard_bytes(out) == uninterrupted[2]  # untouched
    # the same through the Python API
    with pytest.raises(DatasetError, match=r"config\.seed: 3 -> 4"):
        generate(DataConfig.from_yaml(other), out, progress=False)
    # --overwrite replaces the set: seed 4's rows only
    assert cli(other, out, "--num", "2", "--overwrite") == 0
    got = rows(out)
    assert [r["seed"] for r in got] == [4 * 1_000_003, 4 * 1_000_003 + 1] and sorted(shard_bytes(out)) == ["shard-00000.parquet"]


def test_fingerprint_counts_what_changes_rows_not_num_workers_or_paths(tmp_path):
    from gizmo_gym.tasks import default_config, generate_task, save_task, task_path

    base = DataConfig(env=EnvConfig(image_size=32))
    assert fingerprint(base) == fingerprint(DataConfig(env=EnvConfig(image_size=32), num=999, workers=4))
    assert fingerprint_diff(fingerprint(base), fingerprint(DataConfig(env=EnvConfig(image_size=32), shard_size=3,
                                                                      inject=False))) == [
        "config.inject: True -> False", "config.shard_size: 16 -> 3"]
    # a task directory counts by content: a copy elsewhere matches, a changed task does not
    a, b = tmp_path / "a", tmp_path / "b"
    for s in (0, 1):
        t = generate_task(default_config(), s)
        save_task(t, task_path(a, t.task_id))
    shutil.copytree(a, b)
    fa, fb = (fingerprint(DataConfig(env=EnvConfig(tasks=str(d), image_size=32))) for d in (a, b))
    assert fa == fb and fa["tasks"]["source"] == "files"
    t = generate_task(default_config(), 2)
    save_task(t, task_path(b, t.task_id))
    diff = fingerprint_diff(fa, fingerprint(DataConfig(env=EnvConfig(tasks=str(b), image_size=32))))
    assert len(diff) == 1 and diff[0].startswith("tasks.sha256: ")
    assert fingerprint_diff(fingerprint(base), fa) == [
        f"tasks.config: {{{len(fingerprint(base)['tasks']['config'])} fields}} -> (absent)",
        f"tasks.sha256: (absent) -> {fa['tasks']['sha256']!r}",
        "tasks.source: 'generated' -> 'files'"]


def test_truncated_or_changed_shards_are_named_on_load_and_regenerated(conf, uninterrupted, tmp_path, capsys):
    out = tmp_path / "o"
    shutil.copytree(uninterrupted[0], out)
    s1, s2 = out / "data" / "shard-00001.parquet", out / "data" / "shard-00002.parquet"
    s1.write_bytes(s1.read_bytes()[: s1.stat().st_size // 2])
    with pytest.raises(DatasetError, match=f"^{s1}: .* bytes, but manifest.json recorded"):
        load_conversations(out)
    data = bytearray(s2.read_bytes())
    data[len(data) // 2] ^= 0xFF  # same size, footer intact: only the checksum can tell
    s2.write_bytes(bytes(data))
    capsys.readouterr()
    assert cli(conf, out, "--num", str(NUM)) == 0
    err = capsys.readouterr().err
    assert f"{s1}: " in err and f"{s2}: SHA-256 differs from the one manifest.json recorded" in err
    assert err.count("; regenerating it") == 2
    assert rows(out) == uninterrupted[1] and shard_bytes(out) == uninterrupted[2]


def test_a_shard_without_a_manifest_record_is_checked_by_its_footer(uninterrupted, tmp_path):
    out = tmp_path / "o"
    shutil.copytree(uninterrupted[0], out)
    (out / "manifest.json").unlink()  # e.g. shards from several machines merged into one directory
    assert len(load_conversations(out)) == NUM
    s0 = out / "data" / "shard-00000.parquet"
    s0.write_bytes(s0.read_bytes()[:-100])
    with pytest.raises(DatasetError, match=f"^{s0}: not a readable Parquet file"):
        load_conversations(out)


def test_a_killed_writers_temp_file_never_breaks_load_dataset_and_is_cleaned(conf, uninterrupted, tmp_path):
    import datasets as D

    out = tmp_path / "o"
    shutil.copytree(uninterrupted[0], out)
    (out / "data" / "shard-00002.parquet").unlink()
    _, dead = writer_temp(out, live=False)
    assert dead.parent == out / ".tmp" and list(dead.iterdir())
    assert len(D.load_dataset("parquet", data_dir=str(out / "data"), split="train")) == 4
    assert cli(conf, out, "--num", str(NUM)) == 0
    assert not dead.exists() and shard_bytes(out) == uninterrupted[2]


def test_a_second_generator_leaves_a_live_writers_temp_files_alone(conf, uninterrupted, tmp_path, capsys):
    out = tmp_path / "o"
    shutil.copytree(uninterrupted[0], out)
    (out / "data" / "shard-00001.parquet").unlink()
    proc, live = writer_temp(out, live=True)
    try:
        assert cli(conf, out, "--num", str(NUM)) == 0
        assert [p.name for p in live.iterdir()] == ["shard-00001.parquet.1.x.tmp"]
        with pytest.raises(SystemExit):
            cli(conf, out, "--num", str(NUM), "--overwrite")
        assert f"another expert.generate is writing here ({live.name} under .tmp/)" in capsys.readouterr().err
        assert shard_bytes(out) == uninterrupted[2]
    finally:
        proc.kill()
        proc.wait()
    assert cli(conf, out, "--num", str(NUM)) == 0
    assert not live.exists()


def test_shards_without_a_fingerprint_are_not_mixed_in(conf, uninterrupted, tmp_path, capsys):
    out = tmp_path / "o"
    shutil.copytree(uninterrupted[0], out)
    man = json.loads((out / "manifest.json").read_text())
    del man["fingerprint"]  # what expert.generate wrote before fingerprints
    (out / "manifest.json").write_text(json.dumps(man))
    with pytest.raises(SystemExit):
        cli(conf, out, "--num", str(NUM))
    assert "was written by an older expert.generate (manifest.json has no fingerprint)" in capsys.readouterr().err
    (out / "manifest.json").unlink()
    with pytest.raises(SystemExit):
        cli(conf, out, "--num", str(NUM))
    assert "data/ holds shard files but there is no manifest.json" in capsys.readouterr().err

"""trainers.evaluate's journal: a killed run resumes where it stopped, runs only the missing episodes, and ends
with the outputs of an uninterrupted run; a journal of another config is refused (naming the fields)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

import trainers.evaluate as ev
from gizmo_gym.env_config import EnvConfig
from gizmo_gym.errors import ConfigError
from trainers.baselines import make_policy
from trainers.evaluate import JOURNAL_NAME, EvalConfig, Journal, evaluate, main, run_identity, write_outputs
from trainers.policies import Policy

REPO = Path(__file__).resolve().parents[2]


def cfg_for(task_dir, policy="random", **kw):
    return EvalConfig(policy=policy, tasks=str(task_dir), env=EnvConfig(image_size=32, max_turns=6),
                      **{"report_samples": 0, **kw})


def comparable(episodes):
    """Episode records without their timings (the only thing a resumed run may change)."""
    return [{k: v for k, v in e.items() if k != "wall_s"} for e in json.loads(json.dumps(episodes))]


@pytest.fixture
def count_episodes(monkeypatch):
    """Counts the episodes the in-process evaluation runs (``trainers.evaluate.run_episode``)."""
    ran = []
    real = ev.run_episode

    def counted(env, policy, task, x0, initializer, seed, **kw):
        ran.append((task.task_id, initializer))
        return real(env, policy, task, x0, initializer, seed, **kw)

    monkeypatch.setattr(ev, "run_episode", counted)
    return ran


class RaiseAfter(Policy):
    """Wraps a policy; raises once ``n`` episodes have started (the kill of an in-process run)."""

    def __init__(self, inner, n):
        self.inner, self.n, self.started = inner, n, 0

    def reset(self, seed=None):
        self.started += 1
        if self.started > self.n:
            raise KeyboardInterrupt("killed")
        self.inner.reset(seed)

    def act(self, obs):
        return self.inner.act(obs)


@pytest.mark.parametrize("policy", ["random", "expert"])
def test_an_interrupted_run_resumes_with_only_the_missing_episodes(task_dir, tmp_path, count_episodes, policy):
    cfg = cfg_for(task_dir, policy)
    straight = evaluate(cfg, progress=False)
    journal = tmp_path / JOURNAL_NAME
    with pytest.raises(KeyboardInterrupt):
        evaluate(cfg, progress=False, policy=RaiseAfter(make_policy(policy, cfg.seed), 3), journal=journal)
    done = Journal(journal, run_identity(cfg)).done
    assert len(done) == 3
    count_episodes.clear()
    resumed = evaluate(cfg, progress=False, journal=journal)
    assert len(count_episodes) == 8 - 3 and resumed["meta"]["resumed_episodes"] == 3
    ran = {(e["task_id"], e["initializer"]) for e in resumed["episodes"][3:]}
    assert set(count_episodes) == ran  # exactly the episodes after the first three
    assert comparable(resumed["episodes"]) == comparable(straight["episodes"])
    if policy == "expert":  # episodes of different rewards
        assert len({e["reward"] for e in straight["episodes"]}) > 1


def test_a_killed_cli_run_resumes_to_the_outputs_of_a_straight_run(task_dir, tmp_path, count_episodes):
    """SIGKILL a run once its journal holds two episodes; the CLI run again skips them and writes the same files."""
    out = tmp_path / "killed"
    script = f"""
import time
from gizmo_gym.env_config import EnvConfig
from trainers.baselines import make_policy
from trainers.evaluate import EvalConfig, evaluate
from trainers.policies import Policy

class SlowAfterTwo(Policy):  # the third episode takes long enough to be killed in
    def __init__(self):
        self.inner, self.n = make_policy("random", 0), 0
    def reset(self, seed=None):
        self.n += 1
        self.inner.reset(seed)
    def act(self, obs):
        if self.n > 2:
            time.sleep(0.5)
        return self.inner.act(obs)

cfg = EvalConfig(policy="random", tasks={str(task_dir)!r}, env=EnvConfig(image_size=32, max_turns=6), report_samples=0)
evaluate(cfg, progress=False, policy=SlowAfterTwo(), journal={str(out / "episodes.partial.jsonl")!r})
"""
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
    proc = subprocess.Popen([sys.executable, "-c", script], cwd=REPO, env=env, stderr=subprocess.PIPE)
    journal = out / JOURNAL_NAME
    try:
        deadline = time.monotonic() + 120
        while not (journal.is_file() and journal.read_bytes().count(b"\n") >= 3):  # header + 2 episodes
            assert proc.poll() is None, proc.stderr.read().decode()[-2000:]
            assert time.monotonic() < deadline, "no journal lines within 120 s"
            time.sleep(0.02)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == -signal.SIGKILL
    kept = journal.read_bytes().count(b"\n") - 1
    assert 2 <= kept < 8
    flags = ["--policy", "random", "--tasks", str(task_dir), "--image-size", "32", "--max-turns", "6",
             "--report-samples", "0", "--no-progress", "--no-report"]
    count_episodes.clear()
    assert main(flags + ["--out", str(out)]) == 0
    assert len(count_episodes) == 8 - kept
    assert not journal.exists()  # removed once the outputs are written
    assert main(flags + ["--out", str(tmp_path / "straight")]) == 0
    a, b = (json.loads((d / "results.json").read_text()) for d in (out, tmp_path / "straight"))
    assert a["initializers"] == b["initializers"] and a["meta"]["resumed_episodes"] == kept
    assert comparable(json.loads((out / "episodes.json").read_text())) == \
        comparable(json.loads((tmp_path / "straight" / "episodes.json").read_text()))
    table = [line for line in (out / "results.md").read_text().splitlines() if line.startswith("|")]
    assert table == [line for line in (tmp_path / "straight" / "results.md").read_text().splitlines() if line.startswith("|")]


def test_a_torn_last_line_is_cut_off_and_that_episode_runs_again(task_dir, tmp_path, count_episodes):
    cfg = cfg_for(task_dir)
    journal = tmp_path / JOURNAL_NAME
    full = evaluate(cfg, progress=False, journal=journal)
    raw = journal.read_bytes()
    last = raw[: -1].rfind(b"\n") + 1
    journal.write_bytes(raw[: last + (len(raw) - last) // 2])  # a kill in the middle of the last write
    count_episodes.clear()
    again = evaluate(cfg, progress=False, journal=journal)
    assert len(count_episodes) == 1 and again["meta"]["resumed_episodes"] == 7
    assert comparable(again["episodes"]) == comparable(full["episodes"])
    lines = journal.read_text().splitlines()
    assert len(lines) == 1 + 8 and all(json.loads(line) for line in lines)  # the journal reads back whole
    assert len(Journal(journal, run_identity(cfg)).done) == 8


def test_a_journal_of_another_config_is_refused_naming_the_fields_unless_overwrite(task_dir, tmp_path, count_episodes, capsys):
    journal = tmp_path / JOURNAL_NAME
    evaluate(cfg_for(task_dir, initializers=["random", "boxer"]), progress=False, journal=journal)
    other = cfg_for(task_dir, initializers=["random", "boxer"], seed=1)
    other.env = other.env.replace(max_turns=5)
    with pytest.raises(ConfigError) as e:
        evaluate(other, progress=False, journal=journal)
    msg = str(e.value)
    assert "env.max_turns: 6 (journal) vs 5 (this run)" in msg and "seed: 0 (journal) vs 1 (this run)" in msg
    assert "policy" not in msg and "--overwrite" in msg
    # the runtime fields are not part of the identity: a resume may change them
    same = cfg_for(task_dir, initializers=["random", "boxer"], report_samples=3, report_image_size=64)
    count_episodes.clear()
    assert evaluate(same, progress=False, journal=journal)["meta"]["resumed_episodes"] == 4 and not count_episodes
    # the CLI: an error naming the field, exit 2; --overwrite starts over
    flags = ["--policy", "random", "--tasks", str(task_dir), "--initializer", "random,boxer", "--image-size", "32",
             "--max-turns", "6", "--seed", "2", "--no-progress", "--no-report", "--out", str(tmp_path)]
    assert main(flags) == 2
    assert "seed: 0 (journal) vs 2 (this run)" in capsys.readouterr().err
    count_episodes.clear()
    assert main(flags + ["--overwrite"]) == 0 and len(count_episodes) == 4
    assert json.loads((tmp_path / "results.json").read_text())["meta"]["config"]["seed"] == 2


def test_the_journal_of_a_multi_worker_run_resumes_too(task_dir, tmp_path):
    cfg = cfg_for(task_dir, initializers=["random", "any6d"])
    journal = tmp_path / JOURNAL_NAME
    straight = evaluate(cfg, progress=False)
    with pytest.raises(KeyboardInterrupt):
        evaluate(cfg, progress=False, policy=RaiseAfter(make_policy("random", 0), 1), journal=journal)
    cfg.workers = 2
    resumed = evaluate(cfg, progress=False, journal=journal)
    assert resumed["meta"]["resumed_episodes"] == 1
    assert comparable(resumed["episodes"]) == comparable(straight["episodes"])
    assert len(Journal(journal, run_identity(cfg)).done) == 4
    assert len(journal.read_text().splitlines()) == 1 + 4  # the journaled episode was not run again

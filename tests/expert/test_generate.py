"""The SFT conversation writer: format, replay exactness, resume, determinism, the no-context ablation."""

import json
from pathlib import Path

import numpy as np
import pytest

from expert.generate import DataConfig, _make_env, _task_for, generate, load_conversations, write_preview
from gizmo_gym.actions import parse_action


def tiny_cfg(**kw):
    base = dict(num=4, seed=3, image_size=64, shard_size=2, inject_prob=0.9, workers=1)
    base.update(kw)
    return DataConfig(**base)


@pytest.fixture(scope="module")
def generated(tmp_path_factory):
    out = tmp_path_factory.mktemp("conv")
    cfg = tiny_cfg()
    generate(cfg, out, progress=False)
    return cfg, out, load_conversations(out)


def test_format_and_flags(generated):
    cfg, out, ds = generated
    assert len(ds) == cfg.num
    assert sorted(ds.unique("initializer")) == sorted(cfg.initializers)
    n_injected = 0
    for row in ds:
        msgs = row["messages"]
        assert msgs[0]["role"] == "system"
        assistants = [m for m in msgs if m["role"] == "assistant"]
        assert len(assistants) == row["num_turns"] == len(row["actions"])
        for m in assistants:
            parse_action(m["content"][0]["text"])  # every assistant turn parses with the core grammar
        n_parts = sum(p["type"] == "image" for m in msgs for p in m["content"])
        assert n_parts == len(row["images"]) and row["images"][0].size == (64, 64)
        inj = json.loads(row["injections"])
        flags = [m["train"] for m in assistants]
        assert flags == row["train"] and flags.count(False) == len(inj)
        for log in inj:
            assert flags[log["turn"]] is False and assistants[log["turn"]]["content"][0]["text"] == log["injected"]
        assert flags[-1] is True and row["stopped"]
        n_injected += len(inj)
    assert n_injected > 0
    # the injected turns' recovery reached the target
    assert all(r < 1.0 for r in ds["final_rotation_error_deg"]) and all(a < 0.05 for a in ds["final_add_sb_rel"])


def test_replay_reproduces_stored_metrics_exactly(generated):
    cfg, out, ds = generated
    env = _make_env(cfg)
    for row in ds.select(range(2)):
        task = _task_for(env, cfg, row["index"])
        obs, info = env.reset(seed=row["seed"], options={"task": task})
        got = [info["metrics"]]
        for a in row["actions"]:
            obs, r, term, trunc, info = env.step(a)
            got.append(info["metrics"])
        assert json.dumps(got) == row["metrics"]
        assert r == row["final_reward"]
    env.close()


def test_resume_after_a_kill_leaves_no_half_written_shard(generated, tmp_path):
    cfg, out, ds = generated
    import shutil

    shutil.copytree(out, tmp_path / "o")
    data = tmp_path / "o" / "data"
    (data / "shard-00001.parquet").unlink()
    (data / "shard-00001.parquet.tmp").write_bytes(b"half a shard")  # what a kill mid-write leaves
    man = generate(cfg, tmp_path / "o", progress=False)
    assert man["shards_written_now"] == 1 and man["conversations_now"] == 2
    assert not list(data.glob("*.tmp"))
    again = load_conversations(tmp_path / "o")
    assert again["metrics"] == ds["metrics"] and again["actions"] == ds["actions"]


def test_shards_split_the_same_set(generated, tmp_path):
    cfg, out, ds = generated
    generate(cfg, tmp_path / "s", shard_spec=(1, 2), progress=False)
    generate(cfg, tmp_path / "s", shard_spec=(0, 2), progress=False)
    assert load_conversations(tmp_path / "s")["metrics"] == ds["metrics"]


def test_history_none_writes_one_example_per_turn(tmp_path):
    cfg = tiny_cfg(num=2, history="none", shard_size=2)
    generate(cfg, tmp_path, progress=False)
    ds = load_conversations(tmp_path)
    per_conv = {}
    for row in ds:
        assert [m["role"] for m in row["messages"]] == ["system", "user", "assistant"]
        label = parse_action(row["messages"][2]["content"][0]["text"])
        per_conv.setdefault(row["index"], []).append((row["turn"], label.name))
    for idx, turns in per_conv.items():
        turns.sort()
        assert turns[-1][1] == "stop" and all(n in ("update_pose", "stop") for _, n in turns)


def test_preview_html(generated, tmp_path):
    cfg, out, ds = generated
    page = write_preview(ds, tmp_path / "p.html", n=2).read_text()
    assert page.count("<img") >= 4 and "injected error" in page and "<update_pose>" in page.replace("&lt;", "<").replace("&gt;", ">")


def test_bad_config_rejected(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("num: 2\nhistroy: full\n")
    with pytest.raises(ValueError, match="histroy"):
        DataConfig.from_yaml(p)


@pytest.mark.slow
def test_worker_count_does_not_change_the_data(generated, tmp_path):
    cfg, out, ds = generated
    cfg2 = tiny_cfg(workers=2)
    generate(cfg2, tmp_path, progress=False)
    assert load_conversations(tmp_path)["metrics"] == ds["metrics"]

"""The SFT conversation writer: format, replay exactness, resume, determinism, the no-context ablation."""

import json
from pathlib import Path

import numpy as np
import pytest

from expert.data_config import conversation_seed
from expert.generate import DataConfig, generate, load_conversations, main, write_preview
from expert.rollout import conversation_task
from gizmo_gym.actions import parse_action
from gizmo_gym.env_config import EnvConfig, make_env
from gizmo_gym.errors import ConfigError

ROOT = Path(__file__).resolve().parents[2]


def tiny_cfg(env=None, **kw):
    base = dict(num=4, seed=3, shard_size=2, inject_prob=0.9, workers=1)
    base.update(kw)
    return DataConfig(env=env or EnvConfig(image_size=64), **base)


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
    env = make_env(cfg.env)
    for row in ds.select(range(2)):
        task = conversation_task(env, cfg, row["index"])
        obs, info = env.reset(seed=row["seed"], options={"task": task})
        got = [info["metrics"]]
        for a in row["actions"]:
            obs, r, term, trunc, info = env.step(a)
            got.append(info["metrics"])
        assert json.dumps(got) == row["metrics"]
        assert r == row["final_reward"]
    env.close()


def test_resume_removes_an_older_generators_temp_file_from_data(generated, tmp_path):
    cfg, out, ds = generated
    import shutil

    import datasets as D

    shutil.copytree(out, tmp_path / "o")
    data = tmp_path / "o" / "data"
    (data / "shard-00001.parquet").unlink()
    (data / "shard-00001.parquet.tmp").write_bytes(b"")  # what a kill mid-write left before OUT/.tmp existed
    man = generate(cfg, tmp_path / "o", progress=False)
    assert man["shards_written_now"] == 1 and man["conversations_now"] == 2
    assert not list(data.glob("*.tmp"))
    again = D.load_dataset("parquet", data_dir=str(data), split="train")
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


def test_an_image_window_trains_every_turn_once_on_the_context_it_acts_from(tmp_path):
    # the same episodes with full history are the reference: the window changes the conversations, not the actions
    full_cfg = tiny_cfg(num=3, inject_prob=0.5, env=EnvConfig(image_size=64, max_turns=6))
    win_cfg = tiny_cfg(num=3, inject_prob=0.5, env=EnvConfig(image_size=64, max_turns=6, image_history=1))
    generate(full_cfg, tmp_path / "full", progress=False)
    generate(win_cfg, tmp_path / "win", progress=False)
    full = {row["index"]: row for row in load_conversations(tmp_path / "full")}
    trained_full, trained_win = set(), set()
    for i, row in full.items():
        trained_full |= {(i, t) for t, flag in enumerate(row["train"]) if flag}
    n_rows = 0
    for row in load_conversations(tmp_path / "win"):
        n_rows += 1
        i, ref = row["index"], full[row["index"]]
        users = [m for m in row["messages"] if m["role"] == "user"]
        acts = [m for m in row["messages"] if m["role"] == "assistant"]
        t = len(acts) - 1  # the row's last turn
        assert [m["content"][0]["text"] for m in acts] == [m["content"][0]["text"] for m in ref["messages"]
                                                            if m["role"] == "assistant"][:t + 1]
        ref_users = [m for m in ref["messages"] if m["role"] == "user"]
        n_img = [sum(p["type"] == "image" for p in m["content"]) for m in ref_users]
        if row["turn"] == -1:  # turn 0 alone: nothing is dropped yet, the reference's first turn
            assert t == 0 and row["train"] == ref["train"][:1] and row["messages"] == ref["messages"][:3]
        else:
            assert row["turn"] == t >= 1 and row["train"] == [False] * t + [True] and ref["train"][t]
            for u, m in enumerate(users[:-1]):  # older turns keep their text, not their images
                assert m["content"][0]["text"].endswith("(images of this turn omitted)")
                assert [p["type"] for p in m["content"]] == ["text"]
            assert sum(p["type"] == "image" for p in users[-1]["content"]) == n_img[t] == len(row["images"])
            ref_t = ref["images"][sum(n_img[:t]):sum(n_img[:t + 1])]  # the reference's images of turn t
            assert all(np.array_equal(np.asarray(a), np.asarray(b)) for a, b in zip(row["images"], ref_t))
        trained_win |= {(i, k) for k, flag in enumerate(row["train"]) if flag}
    assert trained_win == trained_full and n_rows > len(full)  # every trained turn once, in its own context


def test_preview_html(generated, tmp_path):
    cfg, out, ds = generated
    page = write_preview(ds, tmp_path / "p.html", n=2).read_text()
    assert page.count("<img") >= 4 and "injected error" in page and "<update_pose>" in page.replace("&lt;", "<").replace("&gt;", ">")


def test_conversation_seeds_follow_the_master_seed(generated):
    cfg, out, ds = generated
    # conversation i of master seed 3 uses seed 3 * 1_000_003 + i (gizmo_gym.sharding.SEED_STRIDE)
    assert ds["index"] == list(range(cfg.num))
    assert ds["seed"] == [3_000_009 + i for i in range(cfg.num)] == [conversation_seed(cfg, i) for i in range(cfg.num)]
    assert conversation_seed(DataConfig(seed=3000), 5) == 852_525_358  # (3000 * 1_000_003 + 5) mod (2**31 - 1)


def test_tasks_from_a_directory_are_cycled_in_order_with_fresh_initial_poses(tmp_path):
    from gizmo_gym.tasks import default_config, generate_task, initial_pose_for_task, save_task, task_path

    src = [generate_task(default_config(), s) for s in (0, 1)]
    for t in src:
        save_task(t, task_path(tmp_path, t.task_id))
    cfg = DataConfig(env=EnvConfig(tasks=str(tmp_path), image_size=32), seed=5, initializers=("boxer", "sam3d", "random"))
    env = make_env(cfg.env)
    assert env.unwrapped.num_tasks == 2 and env.unwrapped.task_config is None
    ids = sorted(t.task_id for t in src)
    got = [conversation_task(env, cfg, i) for i in range(4)]
    assert [t.task_id for t in got] == [ids[0], ids[1], ids[0], ids[1]]
    assert [t.initializer for t in got] == ["boxer", "sam3d", "random", "boxer"]
    for i, t in enumerate(got):
        stored = env.unwrapped.task_source[i % 2]
        want = initial_pose_for_task(stored, t.initializer, np.random.default_rng(conversation_seed(cfg, i)))
        assert np.array_equal(t.initial.rotation, want.rotation) and np.array_equal(t.initial.center, want.center)
        assert np.array_equal(t.target.rotation, stored.target.rotation)
    env.close()


def test_a_second_run_in_one_process_uses_its_own_env_options(generated, tmp_path):
    generate(tiny_cfg(env=EnvConfig(image_size=32, ortho=False), num=1, shard_size=1), tmp_path, progress=False)
    row = load_conversations(tmp_path)[0]
    first_user = next(m for m in row["messages"] if m["role"] == "user")
    # 32 px, and no orthographic views: the first observation is the capture and its overlay only
    assert row["images"][0].size == (32, 32) and sum(p["type"] == "image" for p in first_user["content"]) == 2


def test_data_configs_nest_the_env_options():
    tiny = DataConfig.from_yaml(ROOT / "configs/data/tiny.yaml")
    assert tiny.env == EnvConfig(image_size=112, max_turns=12, num_views=1, ortho=True)
    assert (tiny.num, tiny.shard_size, tiny.history, tiny.inject_prob) == (8, 4, "full", 0.35)
    default = DataConfig.from_yaml(ROOT / "configs/data/default.yaml")
    assert default.env == EnvConfig(image_size=336, num_views=4) and (default.num, default.shard_size, default.workers) == (2000, 32, 2)
    no_context = DataConfig.from_yaml(ROOT / "configs/data/no_context.yaml")
    assert no_context.history == "none" and no_context.env == EnvConfig(image_size=448)


@pytest.mark.parametrize("text, match", [
    ("num: 2\nhistroy: full\n", "unknown config key.*histroy"),
    ("image_size: 64\n", "unknown config key.*image_size"),  # env options live under env:
    ("env:\n  num_views: 5\n", r"env\.num_views: expected an integer from 1 to 4, got 5"),
    ("env:\n  imagesize: 64\n", r"env\.imagesize"),
    ("env:\n  initializer: boxer\n", r"env\.initializer: must be null"),
    ("env:\n  exclude_symmetric: true\n", r"env\.exclude_symmetric: must be false"),
    ("initializers: [boxer, sideways]\n", r"initializers: expected a non-empty list"),
    ("initializers: []\n", r"initializers: expected a non-empty list"),
    ("history: some\n", r"history: expected one of \['full', 'none'\], got 'some'"),
    ("image_format: webp\n", r"image_format: expected one of"),
    ("shard_size: 0\n", r"shard_size: expected an integer >= 1, got 0"),
    ("inject_prob: .nan\n", r"inject_prob: expected a number from 0 to 1, got nan"),
    ("inject_prob: 5\n", r"inject_prob: expected a number from 0 to 1, got 5.0"),
    ("inject_max: -3\n", r"inject_max: expected an integer >= 0, got -3"),
    ("max_image_turns: 0\n", r"max_image_turns: expected an integer >= 1 or null, got 0"),
    ("workers: 0\n", r"workers: expected an integer >= 1, got 0"),
    ("num: -2\n", r"num: expected an integer >= 0, got -2"),
    ("seed: -1\n", r"seed: expected an integer from 0 to 2147483646, got -1"),
    ("env:\n  tasks: /nonexistent/tasks\n", r"env\.tasks: no such file or directory: /nonexistent/tasks"),
])
def test_bad_config_rejected_naming_the_file_and_the_field(tmp_path, text, match):
    p = tmp_path / "c.yaml"
    p.write_text(text)
    with pytest.raises(ConfigError, match=match) as err:
        DataConfig.from_yaml(p)
    assert str(err.value).startswith(f"{p}: ") and isinstance(err.value, ValueError)


def test_cli_writes_its_shard_and_reports_bad_values_as_usage_errors(generated, tmp_path, capsys):
    cfg, out, ds = generated
    conf = tmp_path / "data.yaml"
    conf.write_text("seed: 3\nshard_size: 2\ninject_prob: 0.9\nenv:\n  image_size: 64\n")
    assert main(["--config", str(conf), "--num", "4", "--out", str(tmp_path / "o"), "--shard", "1/2", "--no-progress"]) == 0
    assert [p.name for p in (tmp_path / "o" / "data").iterdir()] == ["shard-00001.parquet"]
    assert load_conversations(tmp_path / "o")["metrics"] == ds["metrics"][2:]
    for args, message in ((["--shard", "2/2"], "--shard: expected I/N with N >= 1 and 0 <= I < N, got '2/2'"),
                          (["--num", "-1"], "num: expected an integer >= 0, got -1")):
        with pytest.raises(SystemExit) as exit_:
            main(["--config", str(conf), "--out", str(tmp_path / "bad")] + args)
        assert exit_.value.code == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()


@pytest.mark.parametrize("text, extra, message", [
    ("inject_prob: .nan\n", [], "{p}: inject_prob: expected a number from 0 to 1, got nan"),
    ("initializers: []\n", [], "{p}: initializers: expected a non-empty list of ['random', 'boxer', 'any6d', 'sam3d', 'yaw', 'shift'], got []"),
    ("max_image_turns: 0\n", [], "{p}: max_image_turns: expected an integer >= 1 or null, got 0"),
    ("env:\n  task_config: {d}/missing.yaml\n", [], "{p}: env.task_config: no such file or directory: {d}/missing.yaml"),
    ("env:\n  task_config: {d}/tasks.yaml\n", [], "env.task_config: config: {d}/tasks.yaml: unknown config key(s) bogus"),
    ("num: [\n", [], "{p}: not valid YAML"),
    ("num: 1\n", ["--workers", "0"], "argument --workers: expected an integer >= 1, got 0"),
])
def test_cli_config_errors_are_one_line_without_a_traceback(tmp_path, capsys, text, extra, message):
    p = tmp_path / "c.yaml"
    p.write_text(text.format(d=tmp_path))
    (tmp_path / "tasks.yaml").write_text("bogus: 1\n")
    with pytest.raises(SystemExit) as exit_:
        main(["--config", str(p), "--out", str(tmp_path / "o"), "--no-progress", *extra])
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and err.count("\n") == 1 and err.startswith("python -m expert.generate: error: ")
    assert message.format(p=p, d=tmp_path) in err and "Traceback" not in err
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("field, value", [("initializers", ()), ("inject_prob", float("nan")), ("inject_max", -3),
                                          ("workers", 0), ("inject_prob", True)])
def test_generate_rejects_a_bad_config_before_writing(tmp_path, field, value):
    cfg = tiny_cfg(**{field: value})
    with pytest.raises(ConfigError, match=f"^{field}: expected"):
        generate(cfg, tmp_path / "o", progress=False)
    assert not (tmp_path / "o").exists()


@pytest.mark.slow
def test_worker_count_does_not_change_the_data(generated, tmp_path):
    cfg, out, ds = generated
    cfg2 = tiny_cfg(workers=2)
    generate(cfg2, tmp_path, progress=False)
    assert load_conversations(tmp_path)["metrics"] == ds["metrics"]


def test_dataset_card_reads_the_image_size_under_env(generated):
    from expert.stats import summarize, to_markdown

    cfg, out, ds = generated
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["config"]["env"]["image_size"] == 64 and "image_size" not in manifest["config"]
    assert "(1 workers, 64 px)" in to_markdown(summarize(ds), manifest)
    old = {**manifest, "config": {"workers": 2, "image_size": 448}}  # a set written before env: existed
    assert "(2 workers, 448 px)" in to_markdown(summarize(ds), old)


def test_episode_cli_reports_a_bad_image_size_as_a_usage_error(tmp_path, capsys):
    from expert.__main__ import main as episode_main

    with pytest.raises(SystemExit) as exit_:
        episode_main(["--out", str(tmp_path / "ep"), "--image-size", "8"])
    assert exit_.value.code == 2 and "env.image_size: expected an integer from 32 to 2048, got 8" in capsys.readouterr().err
    assert not (tmp_path / "ep").exists()

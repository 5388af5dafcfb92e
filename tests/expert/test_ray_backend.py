"""The Ray backend (``--ray``) of ``expert.generate`` and ``trainers.evaluate``: the same shards (rows, bytes,
manifest records) and the same episodes as the local process pool, no GL context in the driver, and errors of
a Ray task raised again in the driver as one line naming the shard / block."""

import os
from dataclasses import replace
from pathlib import Path

import pytest

ray = pytest.importorskip("ray", reason="the Ray backend needs ray (pip install 'gizmo-gym[ray]')")

from expert.generate import DataConfig, generate, load_conversations  # noqa: E402
from gizmo_gym.env_config import EnvConfig  # noqa: E402
from gizmo_gym.render.context import context_generation  # noqa: E402
from gizmo_gym.workers import WorkerDied, run_in_ray  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module", autouse=True)
def local_ray():
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    ray.init(num_cpus=2, include_dashboard=False, logging_level="WARNING")
    yield
    ray.shutdown()


def rows(out):
    import datasets as D

    ds = load_conversations(out, checksum=True)
    return ds.cast_column("images", D.List(D.Image(decode=False))).to_list()


def shard_bytes(out):
    return {p.name: p.read_bytes() for p in sorted((Path(out) / "data").glob("shard-*.parquet"))}


def test_generate_with_ray_writes_the_local_runs_files(tmp_path):
    cfg = DataConfig(num=6, seed=3, shard_size=2, inject_prob=0.9, env=EnvConfig(image_size=32), workers=2)
    local = generate(cfg, tmp_path / "local", progress=False)
    import expert.generate as g

    gen, env = context_generation(), g._worker_env
    remote = generate(replace(cfg, workers=1), tmp_path / "ray", progress=False, ray="local")
    # the shards were rolled out and rendered in the Ray workers: no env and no GL context made in this process
    assert context_generation() == gen and g._worker_env is env
    assert remote["shards"] == local["shards"] and len(remote["shards"]) == 3
    assert remote["fingerprint"] == local["fingerprint"] and remote["conversations"] == 6
    assert shard_bytes(tmp_path / "ray") == shard_bytes(tmp_path / "local")
    got, want = rows(tmp_path / "ray"), rows(tmp_path / "local")
    assert got == want and len({r["num_turns"] for r in got}) > 1


def _eval_cfg(**kw):
    from trainers.evaluate import EvalConfig

    return EvalConfig(policy="expert", tasks=str(ROOT / "configs" / "eval" / "tiny_tasks.yaml"), num=12,
                      initializers=["random", "boxer"], env=EnvConfig(image_size=32, max_turns=3), **kw)


def test_evaluate_with_ray_gives_the_local_runs_episodes():
    from trainers.evaluate import evaluate, table_rows

    local = evaluate(_eval_cfg(workers=2), progress=False)
    gen = context_generation()
    remote = evaluate(_eval_cfg(), progress=False, ray="local")
    assert context_generation() == gen
    assert len(remote["episodes"]) == 24  # 2 blocks (8 + 4 tasks) x 2 initializers
    untimed = lambda eps: [{k: v for k, v in e.items() if k != "wall_s"} for e in eps]  # noqa: E731
    assert untimed(remote["episodes"]) == untimed(local["episodes"])
    assert table_rows(remote["episodes"]) == table_rows(local["episodes"])
    assert len({tuple(e["actions"]) for e in remote["episodes"]}) > 12 and remote["meta"]["ray"] == "local"


def test_evaluate_cli_ray_task_error_is_one_line_naming_the_block(tmp_path, capsys):
    from trainers.evaluate import main

    code = main(["--policy", "no-such-policy", "--tasks", str(ROOT / "configs" / "eval" / "tiny_tasks.yaml"),
                 "--num", "10", "--initializer", "random", "--image-size", "32", "--ray", "local", "--no-progress",
                 "--no-report", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip()
    assert code == 2 and "\n" not in err
    assert err.startswith("error: block 0 (tasks 0..7): ") and "no-such-policy" in err


def test_an_address_where_no_cluster_answers_is_a_one_line_error_not_a_hang(tmp_path, capsys):
    import socket

    from trainers.evaluate import main

    with socket.socket() as s:  # a port that was free a moment ago: nothing listens there
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    ray.shutdown()  # run_in_ray connects only when no Ray is running in this process (the module's is stopped)
    try:
        code = main(["--policy", "noop", "--tasks", str(ROOT / "configs" / "eval" / "tiny_tasks.yaml"), "--num", "2",
                     "--initializer", "random", "--image-size", "32", "--ray", f"127.0.0.1:{port}", "--no-progress",
                     "--no-report", "--out", str(tmp_path / "o")])
    finally:
        ray.init(num_cpus=2, include_dashboard=False, logging_level="WARNING")
    err = capsys.readouterr().err.strip()
    assert code == 2 and "\n" not in err
    assert err.startswith(f"error: --ray 127.0.0.1:{port}: no Ray cluster answers there (")


def test_run_in_ray_error_keeps_its_type_and_names_the_job(monkeypatch):
    import ray

    from gizmo_gym.errors import ConfigError
    from gizmo_gym.sharding import parse_shard

    # ray.cancel racing a task's completion aborts the whole driver (ray-project/ray#54846; it killed a CI run
    # here): a failed job must stop the run without cancelling the tasks still out.
    cancelled = []
    monkeypatch.setattr(ray, "cancel", lambda *a, **k: cancelled.append(a))
    with pytest.raises(ConfigError) as e:
        list(run_in_ray(parse_shard, ["0/2", "2/2", "1/2"], "local", label=lambda job: f"spec {job}"))
    assert str(e.value) == "spec 2/2: shard: expected I/N with N >= 1 and 0 <= I < N, got '2/2'"
    assert cancelled == []
    assert list(run_in_ray(parse_shard, ["0/2", "1/3"], "local")) == [(0, 2), (1, 3)]


def test_run_in_ray_dead_worker_is_worker_died_naming_the_job():
    with pytest.raises(WorkerDied, match=r"^exit 3: the Ray task did not finish \(WorkerCrashedError"):
        list(run_in_ray(os._exit, [3], "local", label=lambda job: f"exit {job}"))

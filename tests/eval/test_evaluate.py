"""trainers.evaluate: table columns vs an independent recomputation, noop = initializer statistics, expert
success, hard subset, shards, worker-count determinism, CLI, real YCB-Video frames."""

import json
import subprocess
import sys
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest

from gizmo_gym.env_config import EnvConfig
from gizmo_gym.errors import GizmoError
from gizmo_gym.metrics import add_sb, box_giou_3d, box_iou_3d, diameter, rotation_error_deg
from gizmo_gym.pose import PoseState, transform_points
from trainers.evaluate import EvalConfig, evaluate, merge_results, table_rows, write_outputs

REPO = Path(__file__).resolve().parents[2]
YCBV = REPO / ".." / "shared" / "realdata" / "ycbv"


def run_eval(task_dir, policy, out=None, **kw):
    cfg = EvalConfig(policy=policy, tasks=str(task_dir), env=EnvConfig(image_size=32), report_samples=0, **kw)
    result = evaluate(cfg, progress=False)
    if out is not None:
        write_outputs(result, out, report=False)
    return result


@pytest.fixture(scope="module")
def random_run(task_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("random_run")
    run_eval(task_dir, "random", out)
    return out


def _dense_samples(task, n=6000):
    import trimesh

    mesh = trimesh.Trimesh(task.asset_vertices.astype(np.float64), task.asset_faces, process=False)
    return np.asarray(trimesh.sample.sample_surface(mesh, n, seed=123)[0])


def test_columns_agree_with_metrics_recomputed_from_the_stored_final_poses(random_run, tasks):
    episodes = json.loads((random_run / "episodes.json").read_text())
    table = json.loads((random_run / "results.json").read_text())["initializers"]
    by_id = {t.task_id: t for t in tasks}
    assert len(episodes) == len(tasks) * 4
    for name, entry in table.items():
        eps = [e for e in episodes if e["initializer"] == name]
        iou, giou, rot, add, rel = [], [], [], [], []
        for e in eps:
            t = by_id[e["task_id"]]
            x = PoseState.from_dict(e["final_pose"])
            v = _dense_samples(t)
            gt = transform_points(t.target, v)
            a = add_sb(transform_points(x, v), gt)
            iou.append(box_iou_3d(x, t.target))
            giou.append(box_giou_3d(x, t.target))
            add.append(a)
            rel.append(a / diameter(gt))
            if t.symmetry is None:
                rot.append(rotation_error_deg(x.rotation, t.target.rotation))
            # the stored per-episode metrics are those of the stored pose
            assert e["final_metrics"]["iou_3d"] == pytest.approx(iou[-1], abs=1e-9)
            assert e["final_metrics"]["add_sb_m"] == pytest.approx(a, rel=0.1, abs=1e-3)
        after = entry["after"]
        assert after["n"] == len(eps)
        assert after["iou_3d"] == pytest.approx(np.mean(iou), abs=1e-9)
        assert after["giou_3d"] == pytest.approx(np.mean(giou), abs=1e-9)
        assert after["add_sb_m"] == pytest.approx(np.mean(add), rel=0.1, abs=1e-3)
        if rot:
            assert after["rot_err_deg"] == pytest.approx(np.mean(rot), abs=1e-6)
            assert after["rot_at_5"] == pytest.approx(np.mean(np.array(rot) <= 5), abs=1e-12)
        else:
            assert after["rot_err_deg"] is None
        for k in (0.1, 0.05, 0.01):  # independent samples: at most one episode may sit on the other side
            assert abs(after[f"add_sb_at_{k}"] - np.mean(np.array(rel) < k)) <= 1 / len(eps) + 1e-12
        assert after["mean_turns"] == pytest.approx(np.mean([len(e["actions"]) for e in eps]))
        assert after["mean_reward"] == pytest.approx(np.mean([e["reward"] for e in eps]))
    md = (random_run / "results.md").read_text()
    assert "before refinement" in md and "| random | all | random |" in md
    csv_lines = (random_run / "results.csv").read_text().splitlines()
    assert csv_lines[0].startswith("initializer,dataset,row,n,add_sb_m")


def test_noop_row_equals_the_initializer_statistics(task_dir, tasks):
    from gizmo_gym.tasks.stats import initializer_statistics

    result = run_eval(task_dir, "noop")
    rows = table_rows(result["episodes"])
    stats = initializer_statistics(tasks, seed=0)
    for name, entry in rows.items():
        before, after = entry["before"], entry["after"]
        for k in ("add_sb_m", "add_sb_at_0.1", "add_sb_at_0.05", "add_sb_at_0.01", "iou_3d", "giou_3d", "rot_err_deg", "rot_at_5"):
            assert after[k] == before[k], (name, k)
        assert after["mean_turns"] == 1 and after["stop_rate"] == 1 and after["invalid_rate"] == 0
        eps = [e for e in result["episodes"] if e["initializer"] == name]
        rot = [e["initial_metrics"]["rotation_error_deg"] for e in eps]
        assert before["iou_3d"] == pytest.approx(stats[name]["iou_3d"]["mean"], abs=1e-12)
        assert np.median(rot) == pytest.approx(stats[name]["rotation_error_deg"]["median"], abs=1e-9)
        tr = [e["initial_metrics"]["translation_error_rel"] for e in eps]
        assert np.mean(tr) == pytest.approx(stats[name]["translation_error_rel"]["mean"], abs=1e-12)


def test_expert_row_reaches_the_expert_success_bound(task_dir):
    result = run_eval(task_dir, "expert")
    rows = table_rows(result["episodes"])
    for name, entry in rows.items():
        after = entry["after"]
        # the expert issue's bound: >= 99% with ADD-SB < 0.05 diameter, rotation error < 1 deg, stopped
        assert after["add_sb_at_0.05"] >= 0.99, name
        assert after["stop_rate"] == 1 and after["invalid_rate"] == 0
        if after["rot_err_deg"] is not None:
            assert after["rot_err_deg"] < 1.0
        assert after["iou_3d"] > entry["before"]["iou_3d"]


def test_hard_subset_keeps_asymmetric_large_error_episodes(task_dir, tasks):
    full = run_eval(task_dir, "noop", initializers=["any6d", "random"])
    hard = run_eval(task_dir, "noop", initializers=["any6d", "random"], hard=True, hard_rot_deg=30.0, hard_add_rel=0.1)
    sym = {t.task_id: t.symmetry is not None for t in tasks}
    want = [(e["task_id"], e["initializer"]) for e in full["episodes"] if not sym[e["task_id"]]
            and (e["initial_metrics"]["rotation_error_deg"] > 30 or e["initial_metrics"]["add_sb_rel"] > 0.1)]
    assert [(e["task_id"], e["initializer"]) for e in hard["episodes"]] == want
    assert hard["meta"]["hard"] is True


def _strip(episodes):
    return [{k: v for k, v in e.items() if k != "wall_s"} for e in episodes]


def test_shards_merge_to_the_full_run(task_dir, tmp_path, monkeypatch):
    import trainers.evaluate as ev

    monkeypatch.setattr(ev, "BLOCK", 1)
    full = run_eval(task_dir, "random", initializers=["sam3d"])
    for i in range(2):
        run_eval(task_dir, "random", tmp_path / f"s{i}", initializers=["sam3d"], shard=f"{i}/2")
    merged = merge_results([tmp_path / "s0", tmp_path / "s1"])
    assert _strip(merged["episodes"]) == _strip(full["episodes"])
    assert merged["meta"]["num_tasks"] == 2


@pytest.mark.slow
def test_results_identical_whatever_the_worker_count(task_dir):
    one = run_eval(task_dir, "random", initializers=["boxer", "sam3d"])
    two = run_eval(task_dir, "random", initializers=["boxer", "sam3d"], workers=2)
    assert _strip(one["episodes"]) == _strip(two["episodes"])


def test_bad_inputs_raise_clear_errors(task_dir):
    from trainers.policies import PolicyError

    with pytest.raises(GizmoError, match="shard"):
        EvalConfig(shard="3/2").validate()
    with pytest.raises(GizmoError, match="initializers"):
        EvalConfig(initializers=["oracle"]).validate()
    with pytest.raises(PolicyError, match="unknown policy"):
        run_eval(task_dir, "nonsense", num=1)


@pytest.mark.slow
def test_cli_writes_every_output_and_a_report(task_dir, tmp_path):
    out = tmp_path / "cli"
    r = subprocess.run([sys.executable, "-m", "trainers.evaluate", "--policy", "expert", "--tasks", str(task_dir), "--num", "1",
                        "--initializer", "sam3d", "--image-size", "32", "--report-samples", "1", "--no-progress", "--out", str(out)],
                       cwd=REPO, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    for f in ("results.json", "results.md", "results.csv", "episodes.json", "report.html"):
        assert (out / f).is_file(), f
    page = (out / "report.html").read_text()
    assert "<table>" in page and "<svg" in page and "report_files/" in page and "<pre>" in page
    from trainers.tables import COLUMNS, format_html

    rows = json.loads((out / "results.json").read_text())["initializers"]
    assert format_html(rows, "expert", COLUMNS) in page  # the report's table is the tables module's
    from PIL import Image

    first = sorted((out / "report_files").iterdir())[0]
    w, h = Image.open(first).size
    assert w % 448 == 0 and h % 448 == 0  # a grid of full-size (448 px) re-rendered observation images


@pytest.mark.skipif(not (YCBV / "data").is_dir(), reason="../shared/realdata/ycbv is absent")
@pytest.mark.slow
def test_real_ycbv_frames_evaluate_with_the_expert():
    result = evaluate(EvalConfig(policy="expert", real="ycbv", num=2, initializers=["boxer"], env=EnvConfig(image_size=32),
                                 report_samples=0), progress=False)
    assert {e["dataset"] for e in result["episodes"]} == {"ycbv"}
    rows = table_rows(result["episodes"])
    assert rows["boxer"]["after"]["add_sb_at_0.05"] == 1.0


def test_the_old_import_paths_name_the_moved_objects():
    import trainers.episodes as episodes
    import trainers.evaluate as ev
    import trainers.tables as tables

    assert ev.TaskSource is episodes.TaskSource and ev.run_episode is episodes.run_episode
    assert all(getattr(ev, n) is getattr(tables, n) for n in ("summarize", "table_rows", "format_markdown", "COLUMNS", "HARD_COLUMNS"))


def test_eval_configs_nest_the_env_options(tmp_path):
    from gizmo_gym.errors import ConfigError

    for name, size, views in (("synthetic200", 64, 1), ("ycbv", 64, 1), ("hard", 64, 1)):
        cfg = EvalConfig.from_yaml(REPO / "configs" / "eval" / f"{name}.yaml").validate()
        assert (cfg.env.image_size, cfg.env.num_views, cfg.env.max_turns) == (size, views, 12), name
    bad = {"image_size: 64\n": "image_size", "env:\n  num_views: 5\n": "env.num_views",
           "env:\n  initializer: boxer\n": "env.initializer", "env:\n  tasks: out/t\n": "env.tasks",
           "report_image_size: 8\n": "report_image_size", "workers: 0\n": "workers"}
    for text, field in bad.items():
        path = tmp_path / "bad.yaml"
        path.write_text(text)
        with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
            EvalConfig.from_yaml(path).validate()


def test_cli_flags_set_the_env_options_on_top_of_the_yaml(tmp_path):
    from trainers.evaluate import _parser, config_from_args

    path = tmp_path / "c.yaml"
    path.write_text("policy: expert\nenv:\n  image_size: 64\n  invalid_action: reject\n  max_turns: 9\n")
    a = _parser().parse_args(["--config", str(path), "--image-size", "96", "--num-views", "2", "--shard", "1/3",
                              "--seed", "4", "--out", str(tmp_path / "o")])
    cfg = config_from_args(a)
    assert cfg.env == EnvConfig(image_size=96, num_views=2, max_turns=9, invalid_action="reject")
    assert (cfg.policy, cfg.seed, cfg.shard, cfg.out) == ("expert", 4, "1/3", str(tmp_path / "o"))


def test_a_bad_shard_flag_is_a_usage_error(capsys):
    from trainers.evaluate import main

    with pytest.raises(SystemExit) as e:
        main(["--policy", "noop", "--shard", "2/2", "--out", "x"])
    assert e.value.code == 2 and "--shard" in capsys.readouterr().err


def test_the_evaluation_env_goes_through_gym_make(task_dir):
    import gymnasium as gym

    import trainers.evaluate as ev
    from gizmo_gym.env import GizmoPlacementEnv

    ev._worker_setup(EvalConfig(policy="noop", tasks=str(task_dir), env=EnvConfig(image_size=40, max_turns=3)))
    try:
        env = ev._WORKER["env"]
        assert isinstance(env, gym.Wrapper) and isinstance(env.unwrapped, GizmoPlacementEnv)
        assert (env.unwrapped.image_size, env.unwrapped.max_turns) == (40, 3)
    finally:
        ev._WORKER["env"].close()
        ev._WORKER.clear()


def test_shards_written_before_env_was_nested_still_merge(random_run, tmp_path):
    import shutil

    old = tmp_path / "old"
    shutil.copytree(random_run, old)
    res = json.loads((old / "results.json").read_text())
    cfg = res["meta"]["config"]
    cfg.update({k: cfg["env"][k] for k in ("max_turns", "num_views", "image_size", "invalid_action")})
    del cfg["env"]
    (old / "results.json").write_text(json.dumps(res))
    merged = merge_results([old])
    assert merged["meta"]["config"]["env"] == asdict(EnvConfig(image_size=32))
    assert EvalConfig.from_dict(merged["meta"]["config"]).env.image_size == 32
    write_outputs(merged, tmp_path / "m", report=True)  # the report reads the env options from meta["config"]["env"]
    assert "max 12 turns,\n1 view(s), invalid actions: terminate" in (tmp_path / "m" / "report.html").read_text()


def test_merge_and_combine_of_a_folder_that_is_no_run_are_one_line_errors(tmp_path, capsys):
    from trainers.evaluate import main

    (tmp_path / "notarun").mkdir()
    (tmp_path / "broken").mkdir()
    (tmp_path / "broken" / "episodes.json").write_text("[]")
    (tmp_path / "broken" / "results.json").write_text("{not json")
    for argv, where in ((["--merge", str(tmp_path / "broken"), "--out", str(tmp_path / "m")], "broken/results.json"),
                        (["--combine", str(tmp_path / "notarun"), "--out", str(tmp_path / "c.md")], "notarun/results.json")):
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert err.startswith("error: ") and where in err and "Traceback" not in err and len(err.splitlines()) == 1

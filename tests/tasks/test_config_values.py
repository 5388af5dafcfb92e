"""Task-generation config values out of range, from the user's side (a YAML file through
``TaskGenConfig.from_yaml`` and ``python -m gizmo_gym.tasks generate``): each is one ``TaskConfigError`` (a
``ConfigError`` and a ``TaskError``) ``"config: <file>: <field>: expected <what is allowed>, got <value>"``, before anything
is generated. Before, ``voxel_m: 0``, ``near_duplicate_prob: 2``, ``object_names: []`` were accepted and
``base_seed: -1`` crashed in numpy."""

from pathlib import Path

import pytest

from gizmo_gym.errors import ConfigError, TaskError
from gizmo_gym.tasks.__main__ import main
from gizmo_gym.tasks.generate import TaskConfigError, TaskGenConfig

TINY = Path(__file__).resolve().parents[2] / "configs" / "tasks" / "tiny.yaml"

BAD = [  # (YAML line added to tiny.yaml, field, what is allowed and the value as the message shows them)
    ("voxel_m: 0", "voxel_m", "a finite number > 0.0, got 0.0"),
    ("voxel_m: .nan", "voxel_m", "a finite number > 0.0, got nan"),
    ("near_duplicate_prob: 2", "near_duplicate_prob", "a finite number in [0.0, 1.0], got 2.0"),
    ("near_duplicate_prob: -0.1", "near_duplicate_prob", "a finite number in [0.0, 1.0], got -0.1"),
    ("object_names: []", "object_names", "null (the default pool) or a non-empty list of YCB names "
                                         "(gizmo_gym.tasks.meshes.ycb_names(), e.g. '025_mug'), got []"),
    ("object_names: [025_mug, 999_unicorn]", "object_names", "null (the default pool) or a non-empty list of YCB names "
                                                             "(gizmo_gym.tasks.meshes.ycb_names(), e.g. '025_mug'), got unknown name(s) ['999_unicorn']"),
    ("base_seed: -1", "base_seed", "an integer >= 0, got -1"),
    ("name: ../up", "name", "a task id prefix (1-192 printable characters, without '/' or a backslash"),
    ("name: .hidden", "name", "a task id prefix"),
    ('name: ""', "name", "a task id prefix"),
    ("hfov_deg: 0", "hfov_deg", "a finite number in (0.0, 180.0), got 0.0"),
    ("hfov_deg: .inf", "hfov_deg", "a finite number in (0.0, 180.0), got inf"),
    ("num_frames: 0", "num_frames", "an integer from 1 to 120, got 0"),
    ("keep_frames: 11", "keep_frames", "an integer from 1 to 10, got 11"),
    ("min_visible_px: 0", "min_visible_px", "an integer >= 1, got 0"),
    ("max_points: 99", "max_points", "an integer >= 100, got 99"),
    ("object_samples: 0", "object_samples", "an integer >= 16, got 0"),
    ("targets_per_scene: 0", "targets_per_scene", "an integer from 1 to 64, got 0"),
    ("objects_per_scene: [4, 3]", "objects_per_scene", "[min, max] integers with 1 <= min <= max <= 30, got [4, 3]"),
    ("width: 8", "width", "an integer from 16 to 2048, got 8"),
    ("scene_cache_size: 0", "scene_cache_size", "an integer >= 1, got 0"),
    ("mismatch_level: [0.2, .nan]", "mismatch_level", "[min, max] with 0 <= min <= max <= 1, got [0.2, nan]"),
    ("mismatches: []", "mismatches", "a non-empty subset of"),
    ("depth_noise: {dropout: 1.5}", "depth_noise.dropout", "a finite number in [0.0, 1.0], got 1.5"),
    ("depth_noise: {sigma0_m: .nan}", "depth_noise.sigma0_m", "a finite number >= 0.0, got nan"),
    ("depth_noise: {max_range_m: 0.1}", "depth_noise.max_range_m", "a finite number > 0.15, got 0.1"),
    ("depth_noise: {grazing_full_deg: 60}", "depth_noise.grazing_full_deg", "a finite number in (70.0, 90.0], got 60.0"),
    ("depth_noise: {baseline_m: 0}", "depth_noise.baseline_m", "a finite number > 0.0, got 0.0"),
    ("depth_noise: {storage_step_m: 0}", "depth_noise.storage_step_m", "a finite number > 0.0, got 0.0"),
    ("depth_noise: {subpixel: 0}", "depth_noise.subpixel", "an integer >= 1, got 0"),
    ("depth_noise: {noise_block_px: 0}", "depth_noise.noise_block_px", "an integer >= 1, got 0"),
    ("initializer_config: {boxer_rot_deg: -1}", "initializer_config.boxer_rot_deg", "a finite number >= 0.0, got -1.0"),
    ("initializer_config: {random_rot_deg: 181}", "initializer_config.random_rot_deg", "a finite number in [0.0, 180.0], got 181.0"),
    ("initializer_config: {any6d_pct: 50}", "initializer_config.any6d_pct", "a finite number in [0.0, 50.0), got 50.0"),
    ("initializer_config: {any6d_min_points: 0}", "initializer_config.any6d_min_points", "an integer >= 1, got 0"),
    ("initializer_config: {sam3d_log_scale: .inf}", "initializer_config.sam3d_log_scale", "a finite number in [0.0, 5.0], got inf"),
]


def _config(tmp_path, line: str) -> Path:
    """tiny.yaml with ``line`` replacing the key it sets (or added)."""
    key = line.split(":", 1)[0]
    kept = [ln for ln in TINY.read_text().splitlines() if not ln.startswith(key + ":")]
    p = tmp_path / "bad.yaml"
    p.write_text("\n".join(kept + [line]) + "\n")
    return p


@pytest.mark.parametrize("line,field,allowed", BAD, ids=[b[0] for b in BAD])
def test_out_of_range_value_names_the_file_field_and_range(tmp_path, line, field, allowed):
    path = _config(tmp_path, line)
    with pytest.raises(TaskConfigError) as e:
        TaskGenConfig.from_yaml(path)
    assert str(e.value).startswith(f"config: {path}: {field}: expected {allowed}"), str(e.value)
    assert isinstance(e.value, ConfigError) and isinstance(e.value, TaskError)  # old `except TaskError` still works


def test_the_shipped_configs_still_load():
    for p in sorted(TINY.parent.glob("*.yaml")):
        TaskGenConfig.from_yaml(p)


@pytest.mark.parametrize("line", ["voxel_m: 0", "base_seed: -1", "object_names: []", "depth_noise: {dropout: 2}"])
def test_generate_cli_reports_a_bad_config_in_one_line(tmp_path, capsys, line):
    path = _config(tmp_path, line)
    out = tmp_path / "out"
    assert main(["generate", "--config", str(path), "--num", "2", "--out", str(out), "--workers", "1", "--no-progress"]) == 2
    err = capsys.readouterr().err
    field = line.split(":")[0] if "{" not in line else "depth_noise.dropout"
    assert err.startswith(f"error: config: {path}: {field}: expected ") and err.count("\n") == 1, err
    assert not out.exists()


def test_generate_cli_flags_and_a_corrupt_record_are_one_line_errors(tmp_path, capsys):
    out = tmp_path / "out"
    for flags, msg in ((["--workers", "0"], "error: --workers: expected an integer >= 1, got 0\n"),
                       (["--start", "-3"], "error: --start: expected an integer >= 0, got -3\n"),
                       (["--num", "-1"], "error: --num: expected an integer >= 0, got -1\n")):
        assert main(["generate", "--config", str(TINY), "--num", "1", "--out", str(out), "--no-progress", *flags]) == 2
        assert capsys.readouterr().err == msg
    assert not out.exists()
    out.mkdir()
    (out / "generation.json").write_text("{not json")
    assert main(["generate", "--config", str(TINY), "--num", "1", "--out", str(out), "--workers", "1", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: {out / 'generation.json'}: not a generation record (invalid JSON: ") and err.count("\n") == 1
    assert main(["stats", str(out), "--limit", "0"]) == 2
    assert capsys.readouterr().err == "error: --limit: expected an integer >= 1, got 0\n"

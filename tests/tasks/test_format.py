"""Task file format: bit-exact round trip, validation on save and load, corrupt files, TaskSet."""

import json
import re
import zipfile

import numpy as np
import pytest

from gizmo_gym.errors import TaskError
from gizmo_gym.tasks.format import FORMAT_VERSION, TaskSet, load_task, save_task, task_path, validate_task

from .conftest import make_small_task


def _assert_identical(a, b):
    for name in ("task_id", "category", "referring_text", "initializer", "mismatch", "symmetry", "dataset", "provenance"):
        assert getattr(a, name) == getattr(b, name), name
    for name in ("scene_points", "scene_colors", "asset_vertices", "asset_faces", "asset_colors", "object_points"):
        x, y = getattr(a, name), getattr(b, name)
        if x is None:
            assert y is None, name
            continue
        assert x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes(), name
    for st in ("target", "initial"):
        for k in ("center", "rotation", "size"):
            assert getattr(getattr(a, st), k).tobytes() == getattr(getattr(b, st), k).tobytes()
    assert len(a.frames) == len(b.frames)
    for fa, fb in zip(a.frames, b.frames):
        for k in ("rgb", "depth", "K", "cam_to_world", "mask", "box2d"):
            x, y = getattr(fa, k), getattr(fb, k)
            assert (x is None) == (y is None), k
            if x is not None:
                assert x.dtype == y.dtype and x.tobytes() == y.tobytes(), k


@pytest.mark.parametrize("optional", [True, False])
@pytest.mark.parametrize("compress", [True, False])
def test_round_trip_is_bit_exact(tmp_path, optional, compress):
    t = make_small_task(with_optional=optional)
    p = save_task(t, task_path(tmp_path, t.task_id), compress=compress)
    _assert_identical(t, load_task(p))


def test_round_trip_preserves_awkward_floats(tmp_path):
    t = make_small_task()
    t.scene_points[0] = [np.float32(1e-38), np.float32(-0.0), np.nextafter(np.float32(1), np.float32(2))]
    t.provenance = {"x": 0.1 + 0.2, "tiny": 5e-324}
    _assert_identical(t, load_task(save_task(t, task_path(tmp_path, t.task_id))))


def test_missing_file_and_not_a_zip(tmp_path):
    with pytest.raises(TaskError, match="file"):
        load_task(tmp_path / "nope.task.npz")
    bad = tmp_path / "bad.task.npz"
    bad.write_bytes(b"not a zip at all")
    with pytest.raises(TaskError, match=r"bad\.task\.npz: file: not a readable task archive"):
        load_task(bad)
    with pytest.raises(TaskError, match="file"):
        load_task(bad)


def _rewrite(src, dst_dir, drop=None, replace=None):
    """A copy of task file ``src`` in ``dst_dir`` (same name) without member ``drop``, with ``replace``d members."""
    dst_dir.mkdir(parents=True, exist_ok=True)
    dst = dst_dir / src.name
    with zipfile.ZipFile(src) as zi, zipfile.ZipFile(dst, "w") as zo:
        for info in zi.infolist():
            if info.filename == drop:
                continue
            data = zi.read(info.filename)
            if replace and info.filename in replace:
                data = replace[info.filename]
            zo.writestr(info.filename, data)
    return dst


@pytest.mark.parametrize("member,field", [("scene_points.npy", "scene_points"), ("frames[0].depth.npy", "frames[0].depth"),
                                          ("target.rotation.npy", "target.rotation"), ("meta.json", "meta")])
def test_missing_field_names_it(tmp_path, small_task, member, field):
    p = save_task(small_task, task_path(tmp_path, small_task.task_id))
    b = _rewrite(p, tmp_path / "b", drop=member)
    with pytest.raises(TaskError, match=re.escape(f"{b}: {field}: missing")):
        load_task(b)


def test_corrupt_bytes_name_the_field(tmp_path, small_task):
    p = save_task(small_task, task_path(tmp_path, small_task.task_id), compress=False)
    raw = bytearray(p.read_bytes())
    with zipfile.ZipFile(p) as zf:
        info = zf.getinfo("scene_colors.npy")
    # flip bytes inside the stored member's data: the CRC check must catch it
    start = info.header_offset + 30 + len(info.filename) + len(info.extra) + 200
    raw[start : start + 8] = bytes(255 - b for b in raw[start : start + 8])
    (tmp_path / "c").mkdir()
    bad = tmp_path / "c" / p.name
    bad.write_bytes(bytes(raw))
    with pytest.raises(TaskError, match="scene_colors"):
        load_task(bad)


def test_wrong_dtype_shape_and_bad_pose_rejected_on_load(tmp_path, small_task):
    import io

    p = save_task(small_task, task_path(tmp_path, small_task.task_id))

    def npy(a):
        b = io.BytesIO()
        np.save(b, a)
        return b.getvalue()

    cases = {
        "scene_colors.npy": (npy(np.zeros((500, 3), np.float32)), "scene_colors: expected dtype uint8"),
        "asset_faces.npy": (npy(np.full((12, 3), 99, np.int32)), "asset_faces"),
        "target.rotation.npy": (npy(np.ones((3, 3))), "target: invalid pose"),
        "frames[0].K.npy": (npy(np.eye(4)), r"frames\[0\].K: expected shape"),
        "object_points.npy": (npy(np.full((3, 3), np.nan, np.float32)), "object_points: contains non-finite"),
    }
    for member, (data, msg) in cases.items():
        out = _rewrite(p, tmp_path / f"x{list(cases).index(member)}", replace={member: data})
        with pytest.raises(TaskError, match=msg):
            load_task(out)


def test_format_version_checked(tmp_path, small_task):
    p = save_task(small_task, task_path(tmp_path, small_task.task_id))
    with zipfile.ZipFile(p) as zf:
        meta = json.loads(zf.read("meta.json"))
    meta["format_version"] = FORMAT_VERSION + 1
    meta["a_key_of_version_2"] = 1  # the version is reported, not the unknown key
    b = _rewrite(p, tmp_path / "b", replace={"meta.json": json.dumps(meta).encode()})
    with pytest.raises(TaskError, match="format_version: file has 2, this gizmo_gym reads 1"):
        load_task(b)


def test_validation_on_save(tmp_path, small_task):
    small_task.asset_vertices = small_task.asset_vertices * 2  # not canonical
    with pytest.raises(TaskError, match="asset_vertices: not canonical"):
        save_task(small_task, task_path(tmp_path, small_task.task_id))
    assert not any(tmp_path.iterdir())
    t = make_small_task()
    t.dataset = "somewhere"
    with pytest.raises(TaskError, match="dataset"):
        validate_task(t)
    t = make_small_task()
    t.symmetry = {"type": "discrete", "rotations": [np.diag([1.0, 1, -1]).tolist()]}
    with pytest.raises(TaskError, match="symmetry.rotations"):
        validate_task(t)
    t = make_small_task()
    t.provenance = {"x": object()}
    with pytest.raises(TaskError, match="provenance: expected JSON data"):
        save_task(t, task_path(tmp_path, t.task_id))


def test_taskset_orders_by_id_and_searches_shards(tmp_path):
    for i, sub in [(3, "shard-0"), (1, "shard-1"), (2, "shard-0")]:
        t = make_small_task(f"set-{i:07d}")
        save_task(t, task_path(tmp_path / sub, t.task_id))
    ts = TaskSet(tmp_path)
    assert len(ts) == 3 and ts.ids == ["set-0000001", "set-0000002", "set-0000003"]
    assert ts[0].task_id == "set-0000001" and ts[-1].task_id == "set-0000003"
    assert [t.task_id for t in ts[1:]] == ["set-0000002", "set-0000003"]
    with pytest.raises(IndexError):
        ts[3]
    with pytest.raises(TaskError, match="directory"):
        TaskSet(tmp_path / "missing")

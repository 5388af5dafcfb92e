"""Corrupt and hostile task files, from the user's side (``load_task``, ``TaskSet``, ``python -m gizmo_gym.tasks
stats``): every defect is a ``TaskError`` "<file>: <field>: <what is allowed>" on one line, nothing in a file is
silently dropped, and sizes are checked before anything large is read."""

import io
import json
import re
import struct
import tracemalloc
import zipfile

import numpy as np
import pytest

from gizmo_gym.errors import TaskError
from gizmo_gym.tasks.__main__ import main
from gizmo_gym.tasks.format import MAX_MEMBER_BYTES, MAX_TASK_BYTES, TaskSet, load_task, save_task, task_path

from .conftest import make_small_task


@pytest.fixture
def saved(tmp_path):
    """A valid task file (with mask, box and a continuous symmetry) in ``tmp_path/ok``."""
    t = make_small_task()
    return save_task(t, task_path(tmp_path / "ok", t.task_id))


def _copy(src, dst_dir, *, name=None, meta=None, members=None, drop=()):
    """A copy of task file ``src`` as ``dst_dir/<name or src.name>``: ``meta`` keys updated, ``members`` (name ->
    bytes) replaced or added, ``drop`` members left out."""
    dst_dir.mkdir(parents=True, exist_ok=True)
    dst = dst_dir / (name or src.name)
    members = dict(members or {})
    with zipfile.ZipFile(src) as zi, zipfile.ZipFile(dst, "w", zipfile.ZIP_DEFLATED) as zo:
        for info in zi.infolist():
            if info.filename in drop:
                continue
            data = members.pop(info.filename, None) or zi.read(info.filename)
            if info.filename == "meta.json" and meta:
                data = json.dumps({**json.loads(data), **meta}).encode()
            zo.writestr(info.filename, data)
        for k, data in members.items():
            zo.writestr(k, data)
    return dst


def _npy(a) -> bytes:
    b = io.BytesIO()
    np.save(b, a)
    return b.getvalue()


def _raises(path, field, allowed):
    """``pytest.raises`` for the one-line message ``<path>: <field>: <allowed>...``."""
    return pytest.raises(TaskError, match=re.escape(f"{path}: {field}: {allowed}"))


@pytest.mark.parametrize("frame_has", [
    "yes",                          # not a list
    [[True, True]],                 # one pair for two frames
    [[True, True], [False]],        # not a pair
    [[True, True], [0, 0]],         # not booleans
    [[True, True], None],
])
def test_malformed_frame_has(tmp_path, saved, frame_has):
    bad = _copy(saved, tmp_path / "bad", meta={"frame_has": frame_has})
    with _raises(bad, "frame_has", "expected num_frames (2) pairs [has_mask, has_box2d] of true/false, got "):
        load_task(bad)


def test_bad_layout_fields(tmp_path, saved):
    for i, (meta, field, allowed) in enumerate([
        ({"num_frames": True}, "num_frames", "expected an integer >= 1, got True"),
        ({"num_frames": 0}, "num_frames", "expected an integer >= 1, got 0"),
        ({"has_asset_colors": "no"}, "has_asset_colors", "expected true or false, got 'no'"),
    ]):
        bad = _copy(saved, tmp_path / str(i), meta=meta)
        with _raises(bad, field, allowed):
            load_task(bad)


def test_a_stored_member_the_meta_does_not_declare_is_an_error(tmp_path, saved):
    # frame 0's mask and box are in the file; a meta saying there are none would silently drop them
    bad = _copy(saved, tmp_path / "a", meta={"frame_has": [[False, True], [False, False]]})
    with _raises(bad, "frames[0].mask", "stored in the file but not declared by its meta"):
        load_task(bad)
    extra = _copy(saved, tmp_path / "b", members={"notes.npy": _npy(np.zeros(3))})
    with _raises(extra, "notes", "stored in the file but not declared by its meta"):
        load_task(extra)


def test_unknown_or_repeated_meta_key_and_repeated_member(tmp_path, saved):
    bad = _copy(saved, tmp_path / "a", meta={"colour": "red"})
    with _raises(bad, "meta", "unknown key(s) ['colour']; format 1 has ["):
        load_task(bad)
    meta = zipfile.ZipFile(saved).read("meta.json")
    twice = _copy(saved, tmp_path / "c", members={"meta.json": meta[:-1] + b', "task_id": "other-0000001"}'})
    with _raises(twice, "meta", "key 'task_id' appears twice in an object (expected each key once)"):
        load_task(twice)
    dup = _copy(saved, tmp_path / "b")
    with zipfile.ZipFile(dup, "a") as zf, pytest.warns(UserWarning, match="Duplicate name"):
        zf.writestr("scene_points.npy", _npy(np.zeros((500, 3), np.float32)))
    with _raises(dup, "scene_points", "stored twice in the archive (expected each member once)"):
        load_task(dup)


@pytest.mark.parametrize("symmetry,field,allowed", [
    ({"type": "discrete", "rotations": [[["a", 0, 0], [0, 1, 0], [0, 0, 1]]]}, "symmetry.rotations", "expected real numbers of shape (N, 3, 3)"),
    ({"type": "discrete", "rotations": [[[1, 0, 0], [0, 1], [0, 0, 1]]]}, "symmetry.rotations", "expected real numbers of shape (N, 3, 3), got a ragged list"),
    ({"type": "discrete", "rotations": [[["1", 0, 0], [0, 1, 0], [0, 0, 1]]]}, "symmetry.rotations", "expected real numbers"),  # not 1.0
    ({"type": "discrete", "rotations": [[[True, 0, 0], [0, 1, 0], [0, 0, 1]]]}, "symmetry.rotations", "expected real numbers"),
    ({"type": "discrete", "rotations": [[1, 0, 0]]}, "symmetry.rotations", "expected real numbers of shape (N, 3, 3), got shape (1, 3)"),
    ({"type": "discrete", "rotations": 5}, "symmetry.rotations", "expected real numbers of shape (N, 3, 3), got shape ()"),
    ({"type": "discrete", "rotations": []}, "symmetry.rotations", "expected real numbers of shape (N, 3, 3), got shape (0,)"),
    ({"type": "discrete", "rotations": [[[0, 1, 0], [1, 0, 0], [0, 0, 1]]]}, "symmetry.rotations[0]", "expected a proper rotation"),
    ({"type": "continuous", "axis": ["x", "y", "z"]}, "symmetry.axis", "expected real numbers of shape (3,)"),
    ({"type": "continuous", "axis": [[0, 0], [1]]}, "symmetry.axis", "expected real numbers of shape (3,), got a ragged list"),
    ({"type": "continuous", "axis": [0, 1]}, "symmetry.axis", "expected real numbers of shape (3,), got shape (2,)"),
    ({"type": "continuous", "axis": [0, 0, float("nan")]}, "symmetry.axis", "expected finite numbers"),
    ({"type": "continuous", "axis": [0, 0, 2]}, "symmetry.axis", "expected a unit 3-vector, got norm 2"),
    ({"type": "continuous", "axis": [0, 0, 1], "rotations": []}, "symmetry", "expected null, {'type': 'discrete'"),
    ({"type": "helical"}, "symmetry", "expected null, {'type': 'discrete'"),
    ([1, 2], "symmetry", "expected null, {'type': 'discrete'"),
])
def test_malformed_symmetry(tmp_path, saved, symmetry, field, allowed):
    bad = _copy(saved, tmp_path / "bad", meta={"symmetry": symmetry})
    with _raises(bad, field, allowed):
        load_task(bad)


@pytest.mark.parametrize("task_id", ["..", ".hidden", "a\x00b", "a\nb", "a/b", "a\\b", "", "x" * 201, 7])
def test_bad_task_id_in_a_file(tmp_path, saved, task_id):
    # named as the id would be where a file can be named so (the id is checked before the name)
    name = f"{task_id}.task.npz" if isinstance(task_id, str) and task_id.isprintable() and "/" not in task_id and len(task_id) < 200 else None
    bad = _copy(saved, tmp_path / "bad", name=name, meta={"task_id": task_id})
    with pytest.raises(TaskError) as e:
        load_task(bad)
    msg = str(e.value)
    assert msg.startswith(f"{bad}: task_id: expected ") and "\n" not in msg and "\x00" not in msg
    if isinstance(task_id, str):
        assert "printable characters" in msg and "not starting with '.'" in msg


def test_task_id_must_match_the_file_name(tmp_path, saved):
    bad = _copy(saved, tmp_path / "bad", name="other-0000009.task.npz")  # the meta still says unit-0000001
    with _raises(bad, "task_id", "'unit-0000001' does not match the file name 'other-0000009.task.npz' "
                                 "(a task file is named <task_id>.task.npz)"):
        load_task(bad)
    # TaskSet would list it under the id "other-0000009" and hand out a task whose id differs
    with _raises(bad, "task_id", "'unit-0000001' does not match"):
        TaskSet(tmp_path / "bad")[0]


def test_save_refuses_what_load_would_refuse(tmp_path):
    t = make_small_task()
    for i, (path, tid, field) in enumerate([
        (tmp_path / "a" / "b.task.npz", t.task_id, "task_id: 'unit-0000001' does not match the file name 'b.task.npz'"),
        (tmp_path / "c" / "...task.npz", "..", "task_id: expected 1-200 printable characters"),
        (tmp_path / "d" / "x.task.npz", "x\ny", "task_id: expected 1-200 printable characters"),
    ]):
        t.task_id = tid
        with pytest.raises(TaskError, match=re.escape(f"{path}: {field}")):
            save_task(t, path)
        assert not path.parent.exists()  # nothing written
    t = make_small_task()
    t.provenance = {1: "int keys come back as strings"}
    with pytest.raises(TaskError, match="provenance: would change when written as JSON"):
        save_task(t, task_path(tmp_path / "e", t.task_id))
    t.provenance = {"pair": (1, 2)}  # a tuple comes back as a list: equal data, accepted
    assert load_task(save_task(t, task_path(tmp_path / "f", t.task_id))).provenance == {"pair": [1, 2]}


def test_field_errors_name_the_file_in_taskset_and_the_stats_cli(tmp_path, saved, capsys):
    d = tmp_path / "set"
    save_task(make_small_task("set-0000000"), task_path(d, "set-0000000"))
    good = task_path(d, "set-0000001")
    save_task(make_small_task("set-0000001"), good)
    bad = _copy(good, d / "shard-1", name="set-0000002.task.npz", meta={"task_id": "set-0000002", "frame_has": [[True]]})
    ts = TaskSet(d)
    assert ts[0].task_id == "set-0000000"
    with _raises(bad, "frame_has", "expected num_frames (2) pairs"):
        list(ts)
    assert main(["stats", str(d)]) == 2
    err = capsys.readouterr().err
    assert err == f"error: {bad}: frame_has: expected num_frames (2) pairs [has_mask, has_box2d] of true/false, got [[True]]\n"


# ---------------------------------------------------------------------------------------------
# sizes: checked from the zip directory and the .npy header before anything large is read


def _load_measuring_peak(path) -> tuple[int, str]:
    """``load_task(path)``, which must fail: (peak traced allocation in bytes, the ``TaskError`` message)."""
    tracemalloc.start()
    try:
        with pytest.raises(TaskError) as e:
            load_task(path)
        return tracemalloc.get_traced_memory()[1], str(e.value)
    finally:
        tracemalloc.stop()


def test_a_decompression_bomb_is_refused_before_it_is_read(tmp_path, saved):
    # a real deflate bomb: scene_points declared (and stored) as ~300 MiB of zeros, a ~0.3 MB member on disk
    n = (MAX_MEMBER_BYTES + 2**25) // 12
    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(header, {"descr": "<f4", "fortran_order": False, "shape": (n, 3)})
    bomb = tmp_path / "bomb" / saved.name
    bomb.parent.mkdir()
    with zipfile.ZipFile(saved) as zi, zipfile.ZipFile(bomb, "w", zipfile.ZIP_DEFLATED, compresslevel=1) as zo:
        for info in zi.infolist():
            if info.filename != "scene_points.npy":
                zo.writestr(info.filename, zi.read(info.filename))
        with zo.open("scene_points.npy", "w") as fh:
            fh.write(header.getvalue())
            chunk, left = bytes(2**22), n * 12
            while left:
                fh.write(chunk[: min(left, len(chunk))])
                left -= min(left, len(chunk))
    declared = zipfile.ZipFile(bomb).getinfo("scene_points.npy").file_size
    assert declared > MAX_MEMBER_BYTES and bomb.stat().st_size < 2**21
    peak, msg = _load_measuring_peak(bomb)
    assert peak < declared / 20, peak  # the member was not read
    assert msg == f"{bomb}: scene_points: the archive declares {declared} bytes, more than the {MAX_MEMBER_BYTES} allowed per member"


def test_an_npy_header_larger_than_its_member_is_refused_before_allocating(tmp_path, saved):
    # a 200-byte member whose header declares a 1 GiB array: reading it used to allocate the 1 GiB first
    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(header, {"descr": "<f4", "fortran_order": False, "shape": (2**28 // 3, 3)})
    bad = _copy(saved, tmp_path / "bad", members={"object_points.npy": header.getvalue() + bytes(72)})
    size = len(header.getvalue()) + 2**28 // 3 * 12
    assert size > 2**30 - 100
    peak, msg = _load_measuring_peak(bad)
    assert peak < 2**25, peak  # the declared array was not allocated
    assert msg.startswith(f"{bad}: object_points: the .npy header declares a float32 array of shape ({2**28 // 3}, 3) "
                          f"({size} bytes) but the archive declares {len(header.getvalue()) + 72} bytes for the member")


def _declare_sizes(path, sizes: dict):
    """Rewrite the uncompressed sizes of members in the zip's central directory (what a hostile file can claim)."""
    raw = bytearray(path.read_bytes())
    with zipfile.ZipFile(path) as zf:
        pos = zf.start_dir
    while raw[pos : pos + 4] == b"PK\x01\x02":
        n, e, c = struct.unpack("<HHH", raw[pos + 28 : pos + 34])
        name = raw[pos + 46 : pos + 46 + n].decode()
        if name in sizes:
            raw[pos + 24 : pos + 28] = struct.pack("<I", sizes[name])
        pos += 46 + n + e + c
    path.write_bytes(bytes(raw))


def test_declared_sizes_in_all_are_bounded(tmp_path, saved):
    bad = _copy(saved, tmp_path / "bad")
    each = MAX_MEMBER_BYTES - 2**20
    names = ["scene_points.npy", "scene_colors.npy", "asset_vertices.npy", "object_points.npy", "frames[0].rgb.npy"]
    _declare_sizes(bad, {k: each for k in names})
    total = sum(i.file_size for i in zipfile.ZipFile(bad).infolist())
    assert total > MAX_TASK_BYTES
    with _raises(bad, "file", f"the archive declares {total} bytes in all, more than the {MAX_TASK_BYTES} allowed"):
        load_task(bad)
    # a member whose directory entry claims less than it holds is corrupt (the zip module's CRC check)
    liar = _copy(saved, tmp_path / "liar")
    _declare_sizes(liar, {"scene_colors.npy": 1000})
    with _raises(liar, "scene_colors", "corrupt in the task file (BadZipFile: "):
        load_task(liar)

"""The task format: ``Frame``, ``Task``, and their lossless, versioned, validated file form.

A task file is one ``.npz`` archive (zip of ``.npy`` members, deflate-compressed) named
``<task_id>.task.npz``: every array is stored with its exact dtype and bytes, and the non-array fields go in
one JSON member ``meta``. ``load_task`` checks the zip directory first (member names, and sizes against
``MAX_MEMBER_BYTES`` / ``MAX_META_BYTES`` / ``MAX_TASK_BYTES``, before anything is decompressed), then each
member's ``.npy`` header against its directory size (before the array is allocated), the format version,
every field's presence, type, dtype, shape and finiteness, and the consistency of the fields with each other
and with the file name. Any failure raises ``TaskError`` with the message ``"<file>: <field>: <what is
allowed>"``; a member or meta key the format does not declare is an error too, so nothing in a file is
silently dropped.

``TaskSet(directory)`` is a read-only sequence over the task files below a directory (one file per task,
optionally in shard sub-folders such as the CLI's ``--shard I/N`` outputs), ordered by task id.

This module imports only numpy and ``gizmo_gym.pose`` / ``gizmo_gym.errors``.
"""

from __future__ import annotations

import io
import json
import math
import os
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np

from gizmo_gym.errors import GizmoError, TaskError
from gizmo_gym.pose import PoseState

__all__ = ["Frame", "Task", "save_task", "load_task", "TaskSet", "FORMAT_VERSION", "TASK_SUFFIX", "validate_task",
           "MAX_MEMBER_BYTES", "MAX_META_BYTES", "MAX_TASK_BYTES", "MAX_TASK_ID_CHARS"]

#: Version of the on-disk layout. Bump on any incompatible change; ``load_task`` refuses other versions.
FORMAT_VERSION = 1
#: File name ending of a task file; ``TaskSet`` collects files with this ending.
TASK_SUFFIX = ".task.npz"

#: Largest uncompressed ``.npy`` member ``load_task`` reads (256 MiB: a 4096x4096 float32 depth map is 64 MiB).
MAX_MEMBER_BYTES = 256 * 2**20
#: Largest uncompressed ``meta.json`` member ``load_task`` reads.
MAX_META_BYTES = 16 * 2**20
#: Largest sum of the uncompressed member sizes of one task file (1 GiB).
MAX_TASK_BYTES = 2**30
#: Longest task id (the file name ``<task_id>.task.npz`` then fits the usual 255-byte limit).
MAX_TASK_ID_CHARS = 200

_DATASET_PREFIXES = ("synthetic-room", "synthetic-clutter", "ycbv", "bop:", "upstream:")
#: The keys of ``meta.json`` in this format version (``_task_arrays`` writes exactly these).
_META_KEYS = frozenset({"format_version", "task_id", "num_frames", "category", "referring_text", "initializer", "mismatch",
                        "symmetry", "dataset", "provenance", "has_asset_colors", "frame_has"})
_FRAME_ARRAYS = ("rgb", "depth", "K", "cam_to_world")
_POSE_ARRAYS = ("center", "rotation", "size")


@dataclass(eq=False)
class Frame:
    """One capture frame (OpenCV camera convention: x right, y down, z forward).

    Attributes:
        rgb: (H, W, 3) uint8 colour image.
        depth: (H, W) float32 depth in metres along the optical axis; 0 marks a missing measurement.
        K: (3, 3) float64 pinhole intrinsics.
        cam_to_world: (4, 4) float64 camera-to-world rigid transform.
        mask: (H, W) bool visible mask of the target object, or None when unknown.
        box2d: (4,) float64 target box ``[x1, y1, x2, y2]`` in pixels (x2, y2 exclusive), or None.
    """

    rgb: np.ndarray
    depth: np.ndarray
    K: np.ndarray
    cam_to_world: np.ndarray
    mask: np.ndarray | None = None
    box2d: np.ndarray | None = None

    @property
    def height(self) -> int:
        return int(self.rgb.shape[0])

    @property
    def width(self) -> int:
        return int(self.rgb.shape[1])


@dataclass(eq=False)
class Task:
    """One placement task: what the policy sees, the asset it moves, and the hidden target.

    Attributes:
        task_id: unique id; also the file stem (``<task_id>.task.npz``).
        scene_points: (N, 3) float32 world points (m), fused from the capture's depth.
        scene_colors: (N, 3) uint8 colours of ``scene_points``.
        frames: capture frames in which the target is visible, best-visible first (``frames[0]`` is the
            main view).
        category: target category name (e.g. ``"mug"``).
        referring_text: a referring expression for the target (e.g. ``"the red mug on the table"``).
        asset_vertices: (V, 3) float32 asset vertices in the canonical frame (axis-aligned box centred at
            the origin with unit extents).
        asset_faces: (F, 3) int32 triangle indices into ``asset_vertices``.
        asset_colors: (V, 3) uint8 per-vertex colours, or None.
        target: hidden target pose ``x*`` (the asset placed at ``x*`` has the true object's box).
        initial: initial pose ``x0`` drawn by ``initializer``.
        initializer: name of the initial-pose distribution (see ``gizmo_gym.tasks.INITIALIZERS``).
        mismatch: asset mismatch kind (see ``gizmo_gym.tasks.MISMATCHES``).
        symmetry: None, ``{"type": "discrete", "rotations": [[3x3], ...]}`` or
            ``{"type": "continuous", "axis": [3]}``, in the asset's local frame.
        object_points: (M, 3) float32 surface samples of the TRUE object in world (m).
        dataset: ``"synthetic-room"``, ``"synthetic-clutter"``, ``"ycbv"`` or ``"bop:<name>"``.
        provenance: JSON-serialisable dict (mesh source and licence, seed, generator version, ...).
    """

    task_id: str
    scene_points: np.ndarray
    scene_colors: np.ndarray
    frames: list[Frame]
    category: str
    referring_text: str
    asset_vertices: np.ndarray
    asset_faces: np.ndarray
    asset_colors: np.ndarray | None
    target: PoseState
    initial: PoseState
    initializer: str
    mismatch: str
    symmetry: dict | None
    object_points: np.ndarray
    dataset: str
    provenance: dict = field(default_factory=dict)

    def with_initial(self, initial: PoseState, initializer: str) -> "Task":
        """A shallow copy with another initial pose (arrays are shared, not copied)."""
        fields = {k: getattr(self, k) for k in self.__dataclass_fields__}
        fields.update(initial=initial, initializer=initializer)
        return Task(**fields)


# --------------------------------------------------------------------------------------------------
# validation


def _check_array(name: str, a, dtype, shape: tuple, *, finite: bool = False) -> np.ndarray:
    """``shape`` uses None for a free dimension. Returns the array; raises ``TaskError`` naming ``name``."""
    if not isinstance(a, np.ndarray):
        raise TaskError(f"{name}: expected a numpy array, got {type(a).__name__}")
    if a.dtype != np.dtype(dtype):
        raise TaskError(f"{name}: expected dtype {np.dtype(dtype)}, got {a.dtype}")
    if a.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, a.shape)):
        want = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
        raise TaskError(f"{name}: expected shape {want}, got {a.shape}")
    if finite and not np.isfinite(a).all():
        raise TaskError(f"{name}: contains non-finite values")
    return a


def _short(value, limit: int = 80) -> str:
    """``repr(value)`` cut to ``limit`` characters: one line, whatever the value holds."""
    r = repr(value)
    return r if len(r) <= limit else r[: limit - 3] + "..."


TASK_ID_RULE = (f"1-{MAX_TASK_ID_CHARS} printable characters (no NUL, newline or other control character), "
                "without '/' or a backslash, not starting with '.'")
"""What ``validate_task`` allows as a task id (it is also the file stem)."""


def task_id_problem(task_id) -> str | None:
    """Why ``task_id`` is not a valid task id (``TASK_ID_RULE``), or None when it is."""
    if not isinstance(task_id, str):
        return f"expected a string, got {type(task_id).__name__}"
    if (not 1 <= len(task_id) <= MAX_TASK_ID_CHARS or not task_id.isprintable() or task_id.startswith(".")
            or "/" in task_id or "\\" in task_id):
        return f"expected {TASK_ID_RULE}, got {_short(task_id)}"
    return None


def _number_array(name: str, value, shape: tuple) -> np.ndarray:
    """``value`` (nested lists of real numbers, or a numeric array) as float64 of ``shape`` (None: any length)."""
    def numeric(v) -> bool:
        if isinstance(v, (list, tuple)):
            return all(numeric(x) for x in v)
        if isinstance(v, np.ndarray):
            return v.dtype.kind in "iuf"
        return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, (bool, np.bool_))

    want = "(" + ", ".join("N" if d is None else str(d) for d in shape) + ("," if len(shape) == 1 else "") + ")"
    if not numeric(value):
        raise TaskError(f"{name}: expected real numbers of shape {want}, got {_short(value)}")
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):  # ragged
        raise TaskError(f"{name}: expected real numbers of shape {want}, got a ragged list {_short(value)}") from None
    if a.ndim != len(shape) or any(d is not None and d != n for d, n in zip(shape, a.shape)):
        raise TaskError(f"{name}: expected real numbers of shape {want}, got shape {a.shape}")
    if not np.isfinite(a).all():
        raise TaskError(f"{name}: expected finite numbers, got {_short(value)}")
    return a


def _check_symmetry(sym) -> None:
    if sym is None:
        return
    kinds = {"discrete": "rotations", "continuous": "axis"}
    if not isinstance(sym, dict) or sym.get("type") not in kinds or set(sym) != {"type", kinds[sym["type"]]}:
        raise TaskError("symmetry: expected null, {'type': 'discrete', 'rotations': [3x3, ...]} or "
                        f"{{'type': 'continuous', 'axis': [x, y, z]}}, got {_short(sym)}")
    if sym["type"] == "discrete":
        rots = _number_array("symmetry.rotations", sym["rotations"], (None, 3, 3))
        if len(rots) == 0:
            raise TaskError("symmetry.rotations: expected a non-empty list of 3x3 rotation matrices, got []")
        for i, r in enumerate(rots):
            if not np.allclose(r.T @ r, np.eye(3), atol=1e-6) or np.linalg.det(r) < 0:
                raise TaskError(f"symmetry.rotations[{i}]: expected a proper rotation (R^T R = I, det R = +1)")
    else:
        axis = _number_array("symmetry.axis", sym["axis"], (3,))
        if abs(np.linalg.norm(axis) - 1) > 1e-6:
            raise TaskError(f"symmetry.axis: expected a unit 3-vector, got norm {np.linalg.norm(axis):.6g}")


def validate_task(task: Task) -> None:
    """Check every field of ``task``; raise ``TaskError`` naming the first bad field."""
    why = task_id_problem(task.task_id)
    if why:
        raise TaskError(f"task_id: {why}")
    _check_array("scene_points", task.scene_points, np.float32, (None, 3), finite=True)
    _check_array("scene_colors", task.scene_colors, np.uint8, (len(task.scene_points), 3))
    if not isinstance(task.frames, list) or not task.frames:
        raise TaskError("frames: expected a non-empty list of Frame")
    for i, f in enumerate(task.frames):
        p = f"frames[{i}]"
        if not isinstance(f, Frame):
            raise TaskError(f"{p}: expected a Frame, got {type(f).__name__}")
        rgb = _check_array(f"{p}.rgb", f.rgb, np.uint8, (None, None, 3))
        h, w = rgb.shape[:2]
        depth = _check_array(f"{p}.depth", f.depth, np.float32, (h, w), finite=True)
        if (depth < 0).any():
            raise TaskError(f"{p}.depth: contains negative values (0 marks missing depth)")
        k = _check_array(f"{p}.K", f.K, np.float64, (3, 3), finite=True)
        if k[0, 0] <= 0 or k[1, 1] <= 0 or not np.allclose(k[2], [0, 0, 1]):
            raise TaskError(f"{p}.K: not a pinhole intrinsics matrix (fx, fy > 0, last row [0, 0, 1])")
        c2w = _check_array(f"{p}.cam_to_world", f.cam_to_world, np.float64, (4, 4), finite=True)
        r = c2w[:3, :3]
        if not np.allclose(r.T @ r, np.eye(3), atol=1e-5) or np.linalg.det(r) < 0 or not np.allclose(c2w[3], [0, 0, 0, 1]):
            raise TaskError(f"{p}.cam_to_world: expected a rigid transform (R^T R = I, det R = +1, last row [0, 0, 0, 1])")
        if f.mask is not None:
            _check_array(f"{p}.mask", f.mask, np.bool_, (h, w))
        if f.box2d is not None:
            b = _check_array(f"{p}.box2d", f.box2d, np.float64, (4,), finite=True)
            if b[2] < b[0] or b[3] < b[1]:
                raise TaskError(f"{p}.box2d: expected [x1, y1, x2, y2] with x2 >= x1 and y2 >= y1")
    for name in ("category", "referring_text", "initializer", "mismatch", "dataset"):
        if not isinstance(getattr(task, name), str):
            raise TaskError(f"{name}: expected a string")
    if not task.dataset.startswith(_DATASET_PREFIXES):
        raise TaskError(f"dataset: expected one of {list(_DATASET_PREFIXES[:3])}, 'bop:<name>' or 'upstream:<capture>', got {task.dataset!r}")
    v = _check_array("asset_vertices", task.asset_vertices, np.float32, (None, 3), finite=True)
    if len(v) < 3:
        raise TaskError("asset_vertices: needs at least 3 vertices")
    lo, hi = v.min(0), v.max(0)
    if np.abs(hi - lo - 1.0).max() > 1e-3 or np.abs(hi + lo).max() > 1e-3:
        raise TaskError("asset_vertices: not canonical (axis-aligned box centred at 0 with unit extents)")
    fcs = _check_array("asset_faces", task.asset_faces, np.int32, (None, 3))
    if len(fcs) == 0 or fcs.min() < 0 or fcs.max() >= len(v):
        raise TaskError(f"asset_faces: expected a non-empty list of triangles indexing asset_vertices (0..{len(v) - 1})")
    if task.asset_colors is not None:
        _check_array("asset_colors", task.asset_colors, np.uint8, (len(v), 3))
    for name in ("target", "initial"):
        if not isinstance(getattr(task, name), PoseState):
            raise TaskError(f"{name}: expected a PoseState")
    _check_symmetry(task.symmetry)
    _check_array("object_points", task.object_points, np.float32, (None, 3), finite=True)
    if len(task.object_points) == 0:
        raise TaskError("object_points: expected at least one point, got none")
    if not isinstance(task.provenance, dict):
        raise TaskError("provenance: expected a dict")


# --------------------------------------------------------------------------------------------------
# save / load


def _task_arrays(task: Task) -> tuple[dict[str, np.ndarray], dict]:
    arrays: dict[str, np.ndarray] = {
        "scene_points": task.scene_points,
        "scene_colors": task.scene_colors,
        "asset_vertices": task.asset_vertices,
        "asset_faces": task.asset_faces,
        "object_points": task.object_points,
    }
    if task.asset_colors is not None:
        arrays["asset_colors"] = task.asset_colors
    for name in ("target", "initial"):
        st: PoseState = getattr(task, name)
        arrays[f"{name}.center"] = st.center
        arrays[f"{name}.rotation"] = st.rotation
        arrays[f"{name}.size"] = st.size
    for i, f in enumerate(task.frames):
        for key in ("rgb", "depth", "K", "cam_to_world", "mask", "box2d"):
            val = getattr(f, key)
            if val is not None:
                arrays[f"frames[{i}].{key}"] = val
    meta = {
        "format_version": FORMAT_VERSION,
        "task_id": task.task_id,
        "num_frames": len(task.frames),
        "category": task.category,
        "referring_text": task.referring_text,
        "initializer": task.initializer,
        "mismatch": task.mismatch,
        "symmetry": task.symmetry,
        "dataset": task.dataset,
        "provenance": task.provenance,
        "has_asset_colors": task.asset_colors is not None,
        "frame_has": [[f.mask is not None, f.box2d is not None] for f in task.frames],
    }
    return arrays, meta


def _as_json_value(v):
    """``v`` as ``json.loads`` gives it back (tuples become lists); used to check that nothing changes."""
    if isinstance(v, (list, tuple)):
        return [_as_json_value(x) for x in v]
    if isinstance(v, dict):
        return {k: _as_json_value(x) for k, x in v.items()}
    return v


def _to_json(meta: dict) -> bytes:
    for name in ("symmetry", "provenance"):
        try:
            blob = json.dumps(meta[name], sort_keys=True, allow_nan=False)
        except (TypeError, ValueError, RecursionError) as e:
            raise TaskError(f"{name}: expected JSON data (str keys; str, int, finite float, bool, None, lists, dicts), "
                            f"{type(e).__name__}: {e}") from None
        if json.loads(blob) != _as_json_value(meta[name]):
            raise TaskError(f"{name}: would change when written as JSON (expected str keys; str, int, finite float, "
                            "bool, None, lists, dicts)")
    return json.dumps(meta, sort_keys=True, allow_nan=False).encode("utf-8")


def _show(path: Path) -> str:
    """A path for a one-line message (``repr`` when it holds a newline or another unprintable character)."""
    s = str(path)
    return s if s.isprintable() else repr(s)


def _check_file_name(path: Path, task_id: str) -> None:
    if path.name != task_id + TASK_SUFFIX:
        raise TaskError(f"task_id: {_short(task_id)} does not match the file name {_short(path.name)} "
                        f"(a task file is named <task_id>{TASK_SUFFIX})")


def save_task(task: Task, path: str | os.PathLike, *, compress: bool = True) -> Path:
    """Write ``task`` to ``path`` (one ``.npz`` file), validating it first.

    The write goes to a temporary file renamed into place, so an interrupted run never leaves a
    half-written task behind (the CLI's resume relies on this). Member timestamps are fixed, so equal
    tasks give byte-identical files.

    Args:
        task: the task to write.
        path: destination file, named ``<task_id>.task.npz`` (``task_path(dir, task.task_id)``).
        compress: deflate the members (lossless; smaller, slower).

    Returns:
        The path written.

    Raises:
        TaskError: ``"<path>: <field>: <what is allowed>"`` for an invalid task or a file name other than
            ``<task_id>.task.npz``; nothing is written.
    """
    path = Path(path)
    try:
        validate_task(task)
        _check_file_name(path, task.task_id)
        arrays, meta = _task_arrays(task)
        blob = _to_json(meta)
    except TaskError as e:
        raise TaskError(f"{_show(path)}: {e}") from None
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + f".tmp{os.getpid()}")
    mode = zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED
    def member(name: str) -> zipfile.ZipInfo:
        info = zipfile.ZipInfo(name, date_time=(1980, 1, 1, 0, 0, 0))  # fixed: identical tasks, identical files
        info.compress_type = mode
        return info

    with zipfile.ZipFile(tmp, "w", compression=mode, compresslevel=1 if compress else None) as zf:
        zf.writestr(member("meta.json"), blob)
        for key, arr in arrays.items():
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.ascontiguousarray(arr), allow_pickle=False)
            zf.writestr(member(key + ".npy"), buf.getvalue())
    os.replace(tmp, path)
    return path


#: What reading a damaged or hostile archive member can raise (zlib: corrupt deflate data; NotImplementedError:
#: an unsupported compression method; RuntimeError: an encrypted member; RecursionError: deeply nested JSON).
_READ_ERRORS = (zipfile.BadZipFile, zlib.error, ValueError, OSError, EOFError, NotImplementedError, RuntimeError)


def _field_of(member: str) -> str:
    """The field a member name stands for, shown on one line (``"meta.json"`` is ``meta``)."""
    name = "meta" if member == "meta.json" else member.removesuffix(".npy")
    return name if name.isprintable() and len(name) <= 80 else _short(name)


class _Reader:
    """Members of an open task archive, with every size checked before anything is read."""

    def __init__(self, zf: zipfile.ZipFile):
        self.zf = zf
        self.infos = {}
        for info in zf.infolist():
            if info.filename in self.infos:
                raise TaskError(f"{_field_of(info.filename)}: stored twice in the archive (expected each member once)")
            self.infos[info.filename] = info
        for name, info in self.infos.items():
            cap = MAX_META_BYTES if name == "meta.json" else MAX_MEMBER_BYTES
            if info.file_size > cap:
                raise TaskError(f"{_field_of(name)}: the archive declares {info.file_size} bytes, "
                                f"more than the {cap} allowed per member")
        total = sum(i.file_size for i in self.infos.values())
        if total > MAX_TASK_BYTES:
            raise TaskError(f"file: the archive declares {total} bytes in all, more than the {MAX_TASK_BYTES} allowed")

    def get(self, key: str) -> np.ndarray:
        member = key + ".npy"
        if member not in self.infos:
            raise TaskError(f"{key}: missing from the task file")
        declared = self.infos[member].file_size
        try:
            with self.zf.open(member) as fh:  # the header first: the array it declares must be the member's size
                version = np.lib.format.read_magic(fh)
                if version == (1, 0):
                    shape, _, dtype = np.lib.format.read_array_header_1_0(fh)
                elif version == (2, 0):
                    shape, _, dtype = np.lib.format.read_array_header_2_0(fh)
                else:
                    raise TaskError(f"{key}: expected .npy format 1.0 or 2.0, got {version}")
                expected = fh.tell() + math.prod(shape) * dtype.itemsize
            if dtype.hasobject:
                raise TaskError(f"{key}: expected an array of numbers or booleans, got dtype {dtype}")
            if expected != declared:
                raise TaskError(f"{key}: the .npy header declares a {dtype} array of shape {shape} ({expected} bytes) "
                                f"but the archive declares {declared} bytes for the member; expected them to agree")
            with self.zf.open(member) as fh:
                arr = np.lib.format.read_array(fh, allow_pickle=False)
                fh.read(1)  # at the end of the member: makes the zip module check its CRC
            return arr
        except TaskError:
            raise
        except _READ_ERRORS as e:
            raise TaskError(f"{key}: corrupt in the task file ({type(e).__name__}: {_short(str(e), 120)})") from None

    def meta(self) -> dict:
        if "meta.json" not in self.infos:
            raise TaskError("meta: missing from the task file")
        def no_duplicates(pairs):
            keys = [k for k, _ in pairs]
            if len(set(keys)) != len(keys):
                dup = next(k for k in keys if keys.count(k) > 1)
                raise TaskError(f"meta: key {_short(dup)} appears twice in an object (expected each key once)")
            return dict(pairs)

        try:
            meta = json.loads(self.zf.read("meta.json").decode("utf-8"), object_pairs_hook=no_duplicates)
        except TaskError:
            raise
        except (*_READ_ERRORS, UnicodeDecodeError) as e:
            raise TaskError(f"meta: corrupt in the task file ({type(e).__name__}: {_short(str(e), 120)})") from None
        if not isinstance(meta, dict):
            raise TaskError(f"meta: expected a JSON object, got {type(meta).__name__}")
        return meta


def _meta_field(meta: dict, key: str):
    if key not in meta:
        raise TaskError(f"{key}: missing from the task file's meta")
    return meta[key]


def _check_layout(meta: dict, rd: _Reader) -> list[tuple[bool, bool]]:
    """Check the meta's keys and layout fields and that the archive holds exactly the members they declare;
    return ``frame_has`` as (has_mask, has_box2d) pairs."""
    unknown = sorted(set(meta) - _META_KEYS)
    if unknown:
        raise TaskError(f"meta: unknown key(s) {_short(unknown)}; format {FORMAT_VERSION} has {sorted(_META_KEYS)}")
    for key in sorted(_META_KEYS):
        _meta_field(meta, key)
    n = meta["num_frames"]
    if type(n) is not int or n < 1:
        raise TaskError(f"num_frames: expected an integer >= 1, got {_short(n)}")
    has = meta["frame_has"]
    if (not isinstance(has, list) or len(has) != n
            or not all(isinstance(h, list) and len(h) == 2 and all(type(b) is bool for b in h) for h in has)):
        raise TaskError(f"frame_has: expected num_frames ({n}) pairs [has_mask, has_box2d] of true/false, got {_short(has)}")
    if type(meta["has_asset_colors"]) is not bool:
        raise TaskError(f"has_asset_colors: expected true or false, got {_short(meta['has_asset_colors'])}")
    keys = ["scene_points", "scene_colors", "asset_vertices", "asset_faces", "object_points"]
    keys += ["asset_colors"] * meta["has_asset_colors"]
    keys += [f"{pose}.{k}" for pose in ("target", "initial") for k in _POSE_ARRAYS]
    for i, (has_mask, has_box) in enumerate(has):
        keys += [f"frames[{i}].{k}" for k in _FRAME_ARRAYS]
        keys += [f"frames[{i}].mask"] * has_mask + [f"frames[{i}].box2d"] * has_box
    expected = {"meta.json", *(k + ".npy" for k in keys)}
    extra, missing = sorted(set(rd.infos) - expected), sorted(expected - set(rd.infos))
    if extra:
        raise TaskError(f"{_field_of(extra[0])}: stored in the file but not declared by its meta "
                        "(num_frames, frame_has, has_asset_colors); expected only the declared members")
    if missing:
        raise TaskError(f"{_field_of(missing[0])}: missing from the task file")
    return [tuple(h) for h in has]


def _pose(reader: _Reader, name: str) -> PoseState:
    c, r, s = (reader.get(f"{name}.{k}") for k in _POSE_ARRAYS)
    for k, a, shp in (("center", c, (3,)), ("rotation", r, (3, 3)), ("size", s, (3,))):
        _check_array(f"{name}.{k}", a, np.float64, shp, finite=True)
    try:
        return PoseState(center=c, rotation=r, size=s)
    except GizmoError as e:
        raise TaskError(f"{name}: invalid pose ({e})") from None


def load_task(path: str | os.PathLike) -> Task:
    """Read a task written by ``save_task``; bit-exact, validated (module docstring: what is checked, and
    in which order; the sizes are checked before anything large is read).

    Raises:
        TaskError: ``"<path>: <field>: <what is allowed>"``: the file is missing, not a task file, of another
            format version, too large, named other than ``<task_id>.task.npz``, or a field is missing / corrupt /
            inconsistent / not declared by the format.
    """
    path = Path(path)
    try:
        return _load(path)
    except TaskError as e:
        raise TaskError(f"{_show(path)}: {e}") from None


def _load(path: Path) -> Task:
    if not path.is_file():
        raise TaskError("file: no such task file")
    try:
        zf = zipfile.ZipFile(path)
    except _READ_ERRORS as e:
        raise TaskError(f"file: not a readable task archive ({type(e).__name__}: {_short(str(e), 120)})") from None
    with zf:
        rd = _Reader(zf)
        meta = rd.meta()
        version = _meta_field(meta, "format_version")
        if version != FORMAT_VERSION:
            raise TaskError(f"format_version: file has {_short(version)}, this gizmo_gym reads {FORMAT_VERSION}")
        frame_has = _check_layout(meta, rd)
        why = task_id_problem(meta["task_id"])
        if why:
            raise TaskError(f"task_id: {why}")
        _check_file_name(path, meta["task_id"])
        frames = []
        for i, (has_mask, has_box) in enumerate(frame_has):
            p = f"frames[{i}]"
            frames.append(
                Frame(
                    rgb=rd.get(f"{p}.rgb"),
                    depth=rd.get(f"{p}.depth"),
                    K=rd.get(f"{p}.K"),
                    cam_to_world=rd.get(f"{p}.cam_to_world"),
                    mask=rd.get(f"{p}.mask") if has_mask else None,
                    box2d=rd.get(f"{p}.box2d") if has_box else None,
                )
            )
        task = Task(
            task_id=meta["task_id"],
            scene_points=rd.get("scene_points"),
            scene_colors=rd.get("scene_colors"),
            frames=frames,
            category=meta["category"],
            referring_text=meta["referring_text"],
            asset_vertices=rd.get("asset_vertices"),
            asset_faces=rd.get("asset_faces"),
            asset_colors=rd.get("asset_colors") if meta["has_asset_colors"] else None,
            target=_pose(rd, "target"),
            initial=_pose(rd, "initial"),
            initializer=meta["initializer"],
            mismatch=meta["mismatch"],
            symmetry=meta["symmetry"],
            object_points=rd.get("object_points"),
            dataset=meta["dataset"],
            provenance=meta["provenance"],
        )
    validate_task(task)
    return task


def task_path(directory: str | os.PathLike, task_id: str) -> Path:
    """The conventional file of ``task_id`` inside ``directory``."""
    return Path(directory) / f"{task_id}{TASK_SUFFIX}"


class TaskSet(Sequence[Task]):
    """A read-only sequence over the task files below ``directory`` (searched recursively).

    Tasks are ordered by id (the file stem); ``ts[i]`` loads task ``i`` from disk on each access.

    Example:
        >>> ts = TaskSet("out/tasks")          # doctest: +SKIP
        >>> len(ts), ts.ids[:2], ts[0].category  # doctest: +SKIP
    """

    def __init__(self, directory: str | os.PathLike):
        self.directory = Path(directory)
        if not self.directory.is_dir():
            raise TaskError(f"directory: {self.directory} is not a directory")
        files = {}
        for p in self.directory.rglob("*" + TASK_SUFFIX):
            tid = p.name[: -len(TASK_SUFFIX)]
            if tid in files:
                raise TaskError(f"task_id: {tid!r} appears twice under {self.directory}")
            files[tid] = p
        self._ids = sorted(files)
        self._paths = [files[t] for t in self._ids]

    @property
    def ids(self) -> list[str]:
        """Task ids, in order."""
        return list(self._ids)

    @property
    def paths(self) -> list[Path]:
        return list(self._paths)

    def __len__(self) -> int:
        return len(self._ids)

    def __getitem__(self, i):  # type: ignore[override]
        if isinstance(i, slice):
            return [self[j] for j in range(*i.indices(len(self)))]
        if not isinstance(i, (int, np.integer)) or isinstance(i, (bool, np.bool_)):
            raise TypeError(f"TaskSet indices must be integers or slices, not {type(i).__name__}")
        if not -len(self) <= i < len(self):
            raise IndexError(f"TaskSet index {i} out of range for {len(self)} tasks")
        return load_task(self._paths[i])

    def __iter__(self) -> Iterator[Task]:
        for p in self._paths:
            yield load_task(p)

    def __repr__(self) -> str:
        return f"TaskSet({str(self.directory)!r}, {len(self)} tasks)"

"""The task format: ``Frame``, ``Task``, and their lossless, versioned, validated file form.

A task file is one ``.npz`` archive (zip of ``.npy`` members, deflate-compressed): every array is stored
with its exact dtype and bytes, and the non-array fields go in one JSON member ``meta``. ``load_task``
checks the format version, every field's presence, dtype, shape and finiteness, and the consistency of
the fields with each other; any failure raises ``TaskError`` whose message starts with the field name.

``TaskSet(directory)`` is a read-only sequence over the task files below a directory (one file per task,
optionally in shard sub-folders such as the CLI's ``--shard I/N`` outputs), ordered by task id.

This module imports only numpy and ``gizmo_gym.pose`` / ``gizmo_gym.errors``.
"""

from __future__ import annotations

import io
import json
import os
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np

from gizmo_gym.errors import GizmoError, TaskError
from gizmo_gym.pose import PoseState

__all__ = ["Frame", "Task", "save_task", "load_task", "TaskSet", "FORMAT_VERSION", "TASK_SUFFIX", "validate_task"]

#: Version of the on-disk layout. Bump on any incompatible change; ``load_task`` refuses other versions.
FORMAT_VERSION = 1
#: File name ending of a task file; ``TaskSet`` collects files with this ending.
TASK_SUFFIX = ".task.npz"

_DATASET_PREFIXES = ("synthetic-room", "synthetic-clutter", "ycbv", "bop:", "upstream:")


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


def _check_symmetry(sym) -> None:
    if sym is None:
        return
    if not isinstance(sym, dict) or sym.get("type") not in ("discrete", "continuous"):
        raise TaskError("symmetry: expected None or a dict with type 'discrete' or 'continuous'")
    if sym["type"] == "discrete":
        rots = np.asarray(sym.get("rotations", []), dtype=np.float64)
        if rots.ndim != 3 or rots.shape[1:] != (3, 3) or len(rots) == 0:
            raise TaskError("symmetry.rotations: expected a non-empty list of 3x3 matrices")
        for r in rots:
            if not np.allclose(r.T @ r, np.eye(3), atol=1e-6) or np.linalg.det(r) < 0:
                raise TaskError("symmetry.rotations: contains a matrix that is not a proper rotation")
    else:
        axis = np.asarray(sym.get("axis", []), dtype=np.float64)
        if axis.shape != (3,) or not np.isfinite(axis).all() or abs(np.linalg.norm(axis) - 1) > 1e-6:
            raise TaskError("symmetry.axis: expected a unit 3-vector")


def validate_task(task: Task) -> None:
    """Check every field of ``task``; raise ``TaskError`` naming the first bad field."""
    if not isinstance(task.task_id, str) or not task.task_id or "/" in task.task_id or os.sep in task.task_id:
        raise TaskError("task_id: expected a non-empty string without path separators")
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
            raise TaskError(f"{p}.cam_to_world: not a rigid transform")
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
        raise TaskError("asset_faces: empty or indexes outside asset_vertices")
    if task.asset_colors is not None:
        _check_array("asset_colors", task.asset_colors, np.uint8, (len(v), 3))
    for name in ("target", "initial"):
        if not isinstance(getattr(task, name), PoseState):
            raise TaskError(f"{name}: expected a PoseState")
    _check_symmetry(task.symmetry)
    _check_array("object_points", task.object_points, np.float32, (None, 3), finite=True)
    if len(task.object_points) == 0:
        raise TaskError("object_points: empty")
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


def _to_json(meta: dict) -> bytes:
    try:
        return json.dumps(meta, sort_keys=True, allow_nan=False).encode("utf-8")
    except (TypeError, ValueError) as e:
        raise TaskError(f"provenance/symmetry: not JSON-serialisable ({e})") from None


def save_task(task: Task, path: str | os.PathLike, *, compress: bool = True) -> Path:
    """Write ``task`` to ``path`` (one ``.npz`` file), validating it first.

    The write goes to a temporary file renamed into place, so an interrupted run never leaves a
    half-written task behind (the CLI's resume relies on this). Member timestamps are fixed, so equal
    tasks give byte-identical files.

    Args:
        task: the task to write.
        path: destination file; conventionally ``<dir>/<task_id>.task.npz``.
        compress: deflate the members (lossless; smaller, slower).

    Returns:
        The path written.
    """
    validate_task(task)
    arrays, meta = _task_arrays(task)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + f".tmp{os.getpid()}")
    mode = zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED
    def member(name: str) -> zipfile.ZipInfo:
        info = zipfile.ZipInfo(name, date_time=(1980, 1, 1, 0, 0, 0))  # fixed: identical tasks, identical files
        info.compress_type = mode
        return info

    with zipfile.ZipFile(tmp, "w", compression=mode, compresslevel=1 if compress else None) as zf:
        zf.writestr(member("meta.json"), _to_json(meta))
        for key, arr in arrays.items():
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.ascontiguousarray(arr), allow_pickle=False)
            zf.writestr(member(key + ".npy"), buf.getvalue())
    os.replace(tmp, path)
    return path


class _Reader:
    def __init__(self, zf: zipfile.ZipFile):
        self.zf = zf
        self.names = set(zf.namelist())

    def get(self, key: str, optional: bool = False) -> np.ndarray | None:
        member = key + ".npy"
        if member not in self.names:
            if optional:
                return None
            raise TaskError(f"{key}: missing from the task file")
        try:
            data = self.zf.read(member)
            return np.lib.format.read_array(io.BytesIO(data), allow_pickle=False)
        except (zipfile.BadZipFile, ValueError, OSError, EOFError) as e:
            raise TaskError(f"{key}: corrupt in the task file ({type(e).__name__}: {e})") from None

    def meta(self) -> dict:
        if "meta.json" not in self.names:
            raise TaskError("meta: missing from the task file")
        try:
            meta = json.loads(self.zf.read("meta.json").decode("utf-8"))
        except (zipfile.BadZipFile, ValueError, UnicodeDecodeError, OSError) as e:
            raise TaskError(f"meta: corrupt in the task file ({type(e).__name__}: {e})") from None
        if not isinstance(meta, dict):
            raise TaskError("meta: expected a JSON object")
        return meta


def _meta_field(meta: dict, key: str):
    if key not in meta:
        raise TaskError(f"{key}: missing from the task file's meta")
    return meta[key]


def _pose(reader: _Reader, name: str) -> PoseState:
    c, r, s = (reader.get(f"{name}.{k}") for k in ("center", "rotation", "size"))
    for k, a, shp in (("center", c, (3,)), ("rotation", r, (3, 3)), ("size", s, (3,))):
        _check_array(f"{name}.{k}", a, np.float64, shp, finite=True)
    try:
        return PoseState(center=c, rotation=r, size=s)
    except GizmoError as e:
        raise TaskError(f"{name}: invalid pose ({e})") from None


def load_task(path: str | os.PathLike) -> Task:
    """Read a task written by ``save_task``; bit-exact, validated.

    Raises:
        TaskError: the file is missing, not a task file, of another format version, or a field is
            missing / corrupt / inconsistent. The message starts with the field name.
    """
    path = Path(path)
    if not path.is_file():
        raise TaskError(f"file: no task file at {path}")
    try:
        zf = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError) as e:
        raise TaskError(f"file: {path} is not a readable task archive ({e})") from None
    with zf:
        rd = _Reader(zf)
        meta = rd.meta()
        version = _meta_field(meta, "format_version")
        if version != FORMAT_VERSION:
            raise TaskError(f"format_version: file has {version!r}, this gizmo_gym reads {FORMAT_VERSION}")
        n_frames = _meta_field(meta, "num_frames")
        frame_has = _meta_field(meta, "frame_has")
        if not isinstance(n_frames, int) or n_frames < 1 or not isinstance(frame_has, list) or len(frame_has) != n_frames:
            raise TaskError("num_frames: inconsistent with frame_has in the task file's meta")
        frames = []
        for i in range(n_frames):
            p = f"frames[{i}]"
            has_mask, has_box = frame_has[i]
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
            task_id=_meta_field(meta, "task_id"),
            scene_points=rd.get("scene_points"),
            scene_colors=rd.get("scene_colors"),
            frames=frames,
            category=_meta_field(meta, "category"),
            referring_text=_meta_field(meta, "referring_text"),
            asset_vertices=rd.get("asset_vertices"),
            asset_faces=rd.get("asset_faces"),
            asset_colors=rd.get("asset_colors") if _meta_field(meta, "has_asset_colors") else None,
            target=_pose(rd, "target"),
            initial=_pose(rd, "initial"),
            initializer=_meta_field(meta, "initializer"),
            mismatch=_meta_field(meta, "mismatch"),
            symmetry=_meta_field(meta, "symmetry"),
            object_points=rd.get("object_points"),
            dataset=_meta_field(meta, "dataset"),
            provenance=_meta_field(meta, "provenance"),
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
        if not -len(self) <= i < len(self):
            raise IndexError(f"TaskSet index {i} out of range for {len(self)} tasks")
        return load_task(self._paths[i])

    def __iter__(self) -> Iterator[Task]:
        for p in self._paths:
            yield load_task(p)

    def __repr__(self) -> str:
        return f"TaskSet({str(self.directory)!r}, {len(self)} tasks)"

"""Initial-pose distributions ``x0`` (paper Table 3), each a named, seeded function of the target.

- ``random``: a perturbation of ``x*``: rotation by a uniformly random axis and an angle uniform in
  ``[0, random_rot_deg]``, centre offset uniform in ``±random_trans_rel`` of the target size per local axis,
  per-axis size factor ``exp(U(-random_log_scale, random_log_scale))``.
- ``boxer``: a detector-like box: the target with Gaussian centre noise (``boxer_trans_rel`` of the
  diagonal) and per-axis log-size noise (``boxer_log_scale``), with a random local rotation: the frame is
  turned by one of the 24 axis-aligned reorientations ``M`` drawn uniformly (``R = R* M``; the size stays on
  the local axes, as ``permute_axis`` keeps it) and then by a small random rotation (``boxer_rot_deg``).
  Large rotation error (one ``permute_axis`` away from small), small translation and scale error, like a
  box detector that does not know which face of the object is its front.
- ``any6d``: from the target's observed points (depth + mask of the main view, back-projected): centre =
  centroid, local axes = PCA axes in decreasing variance (right-handed), size = the
  ``any6d_pct``-to-``(100 - any6d_pct)`` percentile range along each axis. The PCA frame's sign and order
  are whatever the data gives; nothing is fixed up with the ground truth.
- ``sam3d``: small local residuals: rotation by ``|N(0, sam3d_rot_deg)|`` about a random axis, centre
  ``N(0, sam3d_trans_rel)`` of the size per local axis, log-size ``N(0, sam3d_log_scale)`` per axis.

One diagnostic distribution, not in the paper (``DIAGNOSTIC_INITIALIZERS``):

- ``yaw``: the target turned about its own local ``yaw_axis`` by exactly ``+yaw_deg`` or ``-yaw_deg`` (sign
  uniform), centre and size exact: ``R0 = R* Rot(axis, ±yaw_deg)``. The one right edit is
  ``rotate <axis> = ∓yaw_deg``; its sign is visible only in the images, so a policy that ignores them gets it
  right half the time (the skill task family of ``configs/tasks/skill.yaml``, docs/training.md).
- ``shift``: the target moved along its own local ``shift_axis`` by exactly ``+shift_rel`` or ``-shift_rel`` of its
  size on that axis (sign uniform), rotation and size exact. The one right edit is ``translate <axis> = ∓shift_rel``
  (the interface's translation is a fraction of the current size); again the sign is in the images only.

Every result is clipped into the pose bounds of ``gizmo_gym.pose`` (sizes in ``[SIZE_MIN_M, SIZE_MAX_M]``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gizmo_gym.config import from_dict
from gizmo_gym.errors import ConfigError, TaskError
from gizmo_gym.pose import AXIS_PERMUTATIONS, SIZE_MAX_M, SIZE_MIN_M, PoseState, axis_angle_matrix, orthonormalize, permutation_matrix  # noqa: F401 (re-exported)

__all__ = ["INITIALIZERS", "DIAGNOSTIC_INITIALIZERS", "ALL_INITIALIZERS", "InitializerConfig", "make_initial_pose", "random_rotation", "axis_angle_matrix"]

#: Names accepted by ``make_initial_pose``.
INITIALIZERS: tuple[str, ...] = ("random", "boxer", "any6d", "sam3d")
#: Diagnostic distributions (not in the paper; never part of the paper's mixes and statistics).
DIAGNOSTIC_INITIALIZERS: tuple[str, ...] = ("yaw", "shift")
#: Every name ``make_initial_pose`` accepts.
ALL_INITIALIZERS: tuple[str, ...] = INITIALIZERS + DIAGNOSTIC_INITIALIZERS
YAW_AXES = ("x", "y", "z")


@dataclass
class InitializerConfig:
    """Ranges of the four initial-pose distributions (see the module docstring for their use).

    Attributes:
        random_rot_deg: ``random``: maximum rotation angle (degrees).
        random_trans_rel: ``random``: maximum centre offset per local axis, in units of the target size.
        random_log_scale: ``random``: maximum ``|log|`` of the per-axis size factor.
        boxer_rot_deg: ``boxer``: std of the small rotation after the axis re-labelling (degrees).
        boxer_trans_rel: ``boxer``: std of the centre noise per world axis, in units of the target diagonal.
        boxer_log_scale: ``boxer``: std of the per-axis log-size noise.
        any6d_pct: ``any6d``: percentile clipped at each end when measuring extents.
        any6d_min_points: ``any6d``: fewest observed points it accepts.
        sam3d_rot_deg: ``sam3d``: std of the rotation angle (degrees).
        sam3d_trans_rel: ``sam3d``: std of the centre offset per local axis, in units of the target size.
        sam3d_log_scale: ``sam3d``: std of the per-axis log-size residual.
        yaw_deg: ``yaw``: the rotation angle (degrees, 1 to 180).
        yaw_axis: ``yaw``: the local axis turned about (``x``, ``y`` or ``z``).
        shift_rel: ``shift``: the offset, in units of the target's size along ``shift_axis`` (0 to 1).
        shift_axis: ``shift``: the local axis moved along (``x``, ``y`` or ``z``).
    """

    random_rot_deg: float = 180.0
    random_trans_rel: float = 0.5
    random_log_scale: float = 0.4
    boxer_rot_deg: float = 5.0
    boxer_trans_rel: float = 0.05
    boxer_log_scale: float = 0.08
    any6d_pct: float = 2.0
    any6d_min_points: int = 10
    sam3d_rot_deg: float = 6.0
    sam3d_trans_rel: float = 0.05
    sam3d_log_scale: float = 0.05
    yaw_deg: float = 45.0
    yaw_axis: str = "z"
    shift_rel: float = 0.5
    shift_axis: str = "x"

    @classmethod
    def from_dict(cls, d: dict | None) -> "InitializerConfig":
        """Build from a mapping (``None``: the defaults); an unknown key or a mistyped value raises ``TaskError``
        naming ``initializer_config.<key>`` (``gizmo_gym.config.from_dict``)."""
        try:
            return from_dict(cls, dict(d or {}), prefix="initializer_config.")
        except ConfigError as e:
            raise TaskError(f"config: {e}") from None


def _random_axis(rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A rotation drawn uniformly from SO(3) (normalised quaternion)."""
    q = rng.normal(size=4)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def _pose(center, rotation, size) -> PoseState:
    return PoseState(center=center, rotation=orthonormalize(rotation), size=np.clip(size, SIZE_MIN_M, SIZE_MAX_M))


def make_initial_pose(name: str, target: PoseState, rng: np.random.Generator, *, observed_points: np.ndarray | None = None,
                      config: InitializerConfig | None = None) -> PoseState:
    """Draw ``x0`` from the initializer ``name``.

    Args:
        name: one of ``ALL_INITIALIZERS``.
        target: the hidden target ``x*`` (unused by ``any6d``).
        rng: the random generator (the only source of randomness).
        observed_points: (N, 3) world points of the target seen in the main view (depth inside the mask);
            required by ``any6d``, ignored by the others.
        config: ranges; defaults to ``InitializerConfig()``.

    Raises:
        TaskError: unknown ``name``, or ``any6d`` without enough observed points.

    Example:
        >>> t = PoseState(center=[0, 0, 1], rotation=np.eye(3), size=[0.1, 0.2, 0.3])
        >>> x0 = make_initial_pose("sam3d", t, np.random.default_rng(0))
        >>> bool(np.linalg.norm(x0.center - t.center) < 0.1)
        True
    """
    cfg = config or InitializerConfig()
    s, r, p = target.size, target.rotation, target.center
    if name == "random":
        q = axis_angle_matrix(_random_axis(rng), np.deg2rad(rng.uniform(0, cfg.random_rot_deg)))
        dp = rng.uniform(-cfg.random_trans_rel, cfg.random_trans_rel, 3) * s
        ds = np.exp(rng.uniform(-cfg.random_log_scale, cfg.random_log_scale, 3))
        return _pose(p + r @ dp, r @ q, s * ds)
    if name == "boxer":
        ex, ez = AXIS_PERMUTATIONS[rng.integers(len(AXIS_PERMUTATIONS))]
        m = permutation_matrix(ex, ez)
        q = axis_angle_matrix(_random_axis(rng), np.deg2rad(abs(rng.normal(0, cfg.boxer_rot_deg))))
        center = p + rng.normal(0, cfg.boxer_trans_rel, 3) * target.diagonal
        size = s * np.exp(rng.normal(0, cfg.boxer_log_scale, 3))
        return _pose(center, q @ r @ m, size)
    if name == "any6d":
        if observed_points is None or len(observed_points) < cfg.any6d_min_points:
            n = 0 if observed_points is None else len(observed_points)
            raise TaskError(f"observed_points: any6d needs at least {cfg.any6d_min_points} observed points of the target, got {n}")
        pts = np.asarray(observed_points, dtype=np.float64)
        c = pts.mean(0)
        cov = np.cov((pts - c).T)
        evals, evecs = np.linalg.eigh(cov)
        axes = evecs[:, ::-1].copy()  # decreasing variance
        if np.linalg.det(axes) < 0:
            axes[:, 2] *= -1
        local = (pts - c) @ axes
        lo = np.percentile(local, cfg.any6d_pct, axis=0)
        hi = np.percentile(local, 100 - cfg.any6d_pct, axis=0)
        return _pose(c, axes, hi - lo)
    if name == "sam3d":
        q = axis_angle_matrix(_random_axis(rng), np.deg2rad(abs(rng.normal(0, cfg.sam3d_rot_deg))))
        dp = rng.normal(0, cfg.sam3d_trans_rel, 3) * s
        ds = np.exp(rng.normal(0, cfg.sam3d_log_scale, 3))
        return _pose(p + r @ dp, r @ q, s * ds)
    if name == "yaw":
        axis = np.eye(3)[YAW_AXES.index(cfg.yaw_axis)]
        sign = 1.0 if rng.integers(2) else -1.0
        return _pose(p, r @ axis_angle_matrix(axis, sign * np.deg2rad(cfg.yaw_deg)), s)
    if name == "shift":
        k = YAW_AXES.index(cfg.shift_axis)
        sign = 1.0 if rng.integers(2) else -1.0
        return _pose(p + r[:, k] * (sign * cfg.shift_rel * s[k]), r, s)
    raise TaskError(f"initializer: unknown name {name!r}; expected one of {list(ALL_INITIALIZERS)}")


def observed_target_points(task, frame_index: int = 0) -> np.ndarray:
    """World points of the target seen in ``task.frames[frame_index]`` (valid depth inside the mask)."""
    from gizmo_gym.tasks.capture import backproject

    f = task.frames[frame_index]
    if f.mask is None:
        raise TaskError(f"frames[{frame_index}].mask: needed for the target's observed points")
    return backproject(f.depth, f.K, f.cam_to_world, f.mask)[0]


def initial_pose_for_task(task, name: str, rng: np.random.Generator, config: InitializerConfig | None = None) -> PoseState:
    """``make_initial_pose`` for an existing task (``any6d`` uses the main view's depth inside the mask)."""
    observed = observed_target_points(task) if task.frames and task.frames[0].mask is not None else None
    return make_initial_pose(name, task.target, rng, observed_points=observed, config=config)

"""The 9-DoF object state and the two state-changing actions of GizmoAct (paper Eq. 2, 5, 6).

State ``x = (p, R, s)``: centre ``p`` (metres, world frame), object-to-world rotation ``R`` and size ``s``,
the extents of the object's 3D box along its local axes (metres). The asset mesh lives in a canonical
frame whose axis-aligned box is centred at the origin with unit extents, so a canonical vertex ``v``
lands at ``p + R (s * v)`` and the object's oriented box is exactly ``(p, R, s)``.

This module is the only implementation of the pose update, the axis permutation and the box corners;
the env, the expert, the renderer and the metrics all call it. It imports only numpy.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Mapping

import numpy as np

from gizmo_gym.errors import PoseError

__all__ = [
    "PoseState",
    "apply_update_pose",
    "apply_permute_axis",
    "permutation_matrix",
    "AXIS_PERMUTATIONS",
    "AXIS_VECTORS",
    "euler_zxy_matrix",
    "axis_angle_matrix",
    "orthonormalize",
    "box_corners",
    "BOX_EDGES",
    "transform_points",
    "solve_update_pose",
    "ROTATE_BOUND_DEG",
    "TRANSLATE_BOUND",
    "SCALE_DELTA_MIN",
    "SCALE_DELTA_MAX",
    "SIZE_MIN_M",
    "SIZE_MAX_M",
]

# Guard rails (the paper gives none). A delta outside its bound is invalid, never clipped.
ROTATE_BOUND_DEG = 180.0  #: |delta_r| per Euler angle, degrees.
TRANSLATE_BOUND = 10.0  #: |delta_p| per axis, in units of the current size.
SCALE_DELTA_MIN = -0.9  #: delta_s >= this, so 1 + delta_s >= 0.1 stays strictly positive.
SCALE_DELTA_MAX = 9.0  #: delta_s <= this (at most a 10x growth per turn).
SIZE_MIN_M = 1e-3  #: every extent of the box stays in [SIZE_MIN_M, SIZE_MAX_M] metres.
SIZE_MAX_M = 100.0
CENTER_BOUND_M = 1e4  #: |p| per axis, metres; keeps the state finite and renderable.

_AXES = "xyz"
#: Signed axis names and their unit vectors in the object's local frame.
AXIS_VECTORS: dict[str, np.ndarray] = {}
for _i, _a in enumerate(_AXES):
    _e = np.zeros(3)
    _e[_i] = 1.0
    AXIS_VECTORS[_a] = _e
    AXIS_VECTORS["-" + _a] = -_e
del _i, _a, _e

_SIGNED = ("x", "-x", "y", "-y", "z", "-z")
#: The 24 valid ``(x, z)`` signed-axis pairs of ``permute_axis`` (Eq. 6): every ordered pair of
#: perpendicular signed axes, enumerated as ``ex`` over (x, -x, y, -y, z, -z), then ``ez`` likewise.
AXIS_PERMUTATIONS: tuple[tuple[str, str], ...] = tuple(
    (ex, ez) for ex in _SIGNED for ez in _SIGNED if ex.lstrip("-") != ez.lstrip("-")
)


@dataclass(frozen=True, eq=False)
class PoseState:
    """An object's 9-DoF state: ``center`` (3,) m, ``rotation`` (3, 3) object-to-world, ``size`` (3,) m.

    Arrays are copied to float64 and validated: finite, ``rotation`` a proper rotation (to 1e-6),
    ``size`` strictly positive. Instances are immutable; every update returns a new state.

    Example:
        >>> s = PoseState(center=[0, 0, 1], rotation=np.eye(3), size=[0.2, 0.1, 0.3])
        >>> s.size.tolist()
        [0.2, 0.1, 0.3]
    """

    center: np.ndarray
    rotation: np.ndarray
    size: np.ndarray

    def __post_init__(self) -> None:
        c = np.array(self.center, dtype=np.float64).reshape(-1)
        r = np.array(self.rotation, dtype=np.float64)
        s = np.array(self.size, dtype=np.float64).reshape(-1)
        if c.shape != (3,) or r.shape != (3, 3) or s.shape != (3,):
            raise PoseError(f"PoseState needs center (3,), rotation (3, 3), size (3,); got {c.shape}, {r.shape}, {s.shape}")
        if not (np.isfinite(c).all() and np.isfinite(r).all() and np.isfinite(s).all()):
            raise PoseError("PoseState has a non-finite value")
        if (s <= 0).any():
            raise PoseError(f"PoseState size must be strictly positive, got {s.tolist()}")
        if not np.allclose(r.T @ r, np.eye(3), atol=1e-6) or np.linalg.det(r) < 0:
            raise PoseError("PoseState rotation is not a proper rotation matrix")
        for name, arr in (("center", c), ("rotation", r), ("size", s)):
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    @property
    def diagonal(self) -> float:
        """Length of the box diagonal, metres."""
        return float(np.linalg.norm(self.size))

    def matrix(self) -> np.ndarray:
        """4x4 affine map from canonical asset coordinates to world: ``[R diag(s) | p]``."""
        m = np.eye(4)
        m[:3, :3] = self.rotation * self.size[None, :]
        m[:3, 3] = self.center
        return m

    def to_dict(self) -> dict:
        """Plain-Python form, as in the env's ``info["pose"]``."""
        return {"center": self.center.tolist(), "rotation": self.rotation.tolist(), "size": self.size.tolist()}

    @classmethod
    def from_dict(cls, d: Mapping) -> "PoseState":
        return cls(center=d["center"], rotation=d["rotation"], size=d["size"])

    def allclose(self, other: "PoseState", atol: float = 1e-9) -> bool:
        return bool(
            np.allclose(self.center, other.center, atol=atol)
            and np.allclose(self.rotation, other.rotation, atol=atol)
            and np.allclose(self.size, other.size, atol=atol)
        )

    def __repr__(self) -> str:
        return f"PoseState(center={self.center.round(4).tolist()}, size={self.size.round(4).tolist()}, rotation={self.rotation.round(4).tolist()})"


def as_pose(x) -> PoseState:
    """Accept a ``PoseState`` or a ``(center, rotation, size)`` tuple."""
    if isinstance(x, PoseState):
        return x
    c, r, s = x
    return PoseState(center=c, rotation=r, size=s)


def euler_zxy_matrix(z_deg: float, x_deg: float, y_deg: float) -> np.ndarray:
    """``Rz(z) @ Rx(x) @ Ry(y)`` with angles in degrees (scipy ``from_euler("ZXY", [z, x, y])``)."""
    z, x, y = np.deg2rad([z_deg, x_deg, y_deg])
    cz, sz, cx, sx, cy, sy = np.cos(z), np.sin(z), np.cos(x), np.sin(x), np.cos(y), np.sin(y)
    rz = np.array([[cz, -sz, 0.0], [sz, cz, 0.0], [0.0, 0.0, 1.0]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cx, -sx], [0.0, sx, cx]])
    ry = np.array([[cy, 0.0, sy], [0.0, 1.0, 0.0], [-sy, 0.0, cy]])
    return rz @ rx @ ry


def axis_angle_matrix(axis, angle_rad: float) -> np.ndarray:
    """Rodrigues' rotation about ``axis`` (normalised here) by ``angle_rad`` radians."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    k = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    return np.eye(3) + np.sin(angle_rad) * k + (1.0 - np.cos(angle_rad)) * (k @ k)


def orthonormalize(r: np.ndarray) -> np.ndarray:
    """The proper rotation nearest to ``r`` in Frobenius norm (polar decomposition via SVD)."""
    u, _, vt = np.linalg.svd(r)
    d = np.sign(np.linalg.det(u @ vt))
    return u @ np.diag([1.0, 1.0, d]) @ vt


def _vec(d: Mapping[str, float] | None, keys: str) -> np.ndarray:
    if not d:
        return np.zeros(3)
    unknown = set(d) - set(keys) - {"order"}
    if unknown:
        raise PoseError(f"unknown keys {sorted(unknown)}; expected a subset of {list(keys)}")
    return np.array([float(d.get(k, 0.0)) for k in keys], dtype=np.float64)


def apply_update_pose(
    state: PoseState,
    rotate: Mapping[str, float] | None = None,
    translate: Mapping[str, float] | None = None,
    scale: Mapping[str, float] | None = None,
) -> PoseState:
    """Paper Eq. 5, in the object's local frame, rotation first.

    ``R' = R · R_ZXY(δr)``, ``s' = s ⊙ (1 + δs)``, ``p' = p + R' (δp ⊙ s)``; ``rotate`` is
    ``{"z", "x", "y"}`` in degrees, ``translate`` and ``scale`` are ``{"x", "y", "z"}`` in units of the
    current size. Missing keys (or fields) are zero. Raises ``PoseError`` for a delta beyond its bound
    or a result whose size leaves ``[SIZE_MIN_M, SIZE_MAX_M]``.

    Example:
        >>> s0 = PoseState(center=[0, 0, 0], rotation=np.eye(3), size=[2.0, 1.0, 1.0])
        >>> s1 = apply_update_pose(s0, rotate={"z": 90}, translate={"x": 0.5})
        >>> np.round(s1.center, 6).tolist()  # half the x-extent along the *rotated* local x (= world y)
        [0.0, 1.0, 0.0]
    """
    d_rot = _vec(rotate, "zxy")
    d_trans = _vec(translate, "xyz")
    d_scale = _vec(scale, "xyz")
    check_update_bounds(d_rot, d_trans, d_scale)
    r_new = orthonormalize(state.rotation @ euler_zxy_matrix(*d_rot))
    s_new = state.size * (1.0 + d_scale)
    p_new = state.center + r_new @ (d_trans * state.size)
    _check_result(p_new, s_new)
    return PoseState(center=p_new, rotation=r_new, size=s_new)


def check_update_bounds(d_rot: np.ndarray, d_trans: np.ndarray, d_scale: np.ndarray) -> None:
    """Raise ``PoseError`` naming the first delta outside its documented bound."""
    for name, vals, keys, lo, hi in (
        ("rotate", d_rot, "zxy", -ROTATE_BOUND_DEG, ROTATE_BOUND_DEG),
        ("translate", d_trans, "xyz", -TRANSLATE_BOUND, TRANSLATE_BOUND),
        ("scale", d_scale, "xyz", SCALE_DELTA_MIN, SCALE_DELTA_MAX),
    ):
        for k, v in zip(keys, vals):
            if not np.isfinite(v):
                raise PoseError(f"{name}.{k} must be a finite number")
            if not lo <= v <= hi:
                raise PoseError(f"{name}.{k}={v:g} is outside [{lo:g}, {hi:g}]")


def _check_result(center: np.ndarray, size: np.ndarray) -> None:
    if (size < SIZE_MIN_M).any() or (size > SIZE_MAX_M).any():
        raise PoseError(f"the update would make the size {np.round(size, 5).tolist()} m, outside [{SIZE_MIN_M:g}, {SIZE_MAX_M:g}] m")
    if (np.abs(center) > CENTER_BOUND_M).any():
        raise PoseError(f"the update would move the centre beyond {CENTER_BOUND_M:g} m")


def permutation_matrix(x: str, z: str) -> np.ndarray:
    """Paper Eq. 6: ``M(e_x, e_z) = [e_x, e_z × e_x, e_z]`` (columns). Raises ``PoseError`` if invalid."""
    try:
        ex, ez = AXIS_VECTORS[x], AXIS_VECTORS[z]
    except (KeyError, TypeError):
        raise PoseError(f"axis names must be one of {list(_SIGNED)}, got x={x!r}, z={z!r}") from None
    if abs(float(ex @ ez)) > 0.5:
        raise PoseError(f"x={x!r} and z={z!r} are parallel; permute_axis needs two perpendicular axes")
    return np.stack([ex, np.cross(ez, ex), ez], axis=1)


def apply_permute_axis(state: PoseState, x: str, z: str) -> PoseState:
    """Paper Eq. 6: ``R' = R · M(e_x, e_z)``; centre and size unchanged (size stays on the local axes).

    Example:
        >>> s0 = PoseState(center=[0, 0, 0], rotation=np.eye(3), size=[1, 2, 3])
        >>> apply_permute_axis(s0, "y", "x").rotation[:, 0].tolist()  # new local x = old local y
        [0.0, 1.0, 0.0]
    """
    m = permutation_matrix(x, z)
    return PoseState(center=state.center.copy(), rotation=state.rotation @ m, size=state.size.copy())


# Box corners: corner i has local sign vector (sx, sy, sz) = itertools.product((-1, 1), repeat=3)[i],
# i.e. i = 4*[sx > 0] + 2*[sy > 0] + [sz > 0]; corner = p + R (s ⊙ signs / 2).
_CORNER_SIGNS = np.array(list(itertools.product((-1.0, 1.0), repeat=3)))
#: The 12 edges of the box as pairs of corner indices (corners differing in exactly one sign).
BOX_EDGES: tuple[tuple[int, int], ...] = tuple(
    (i, j) for i in range(8) for j in range(i + 1, 8) if bin(i ^ j).count("1") == 1
)


def box_corners(state) -> np.ndarray:
    """The 8 corners (8, 3) of the oriented box, ordered as documented above (index bits = z, y, x)."""
    st = as_pose(state)
    return st.center + (_CORNER_SIGNS * (0.5 * st.size)) @ st.rotation.T


def transform_points(state: PoseState, canonical_points: np.ndarray) -> np.ndarray:
    """Map canonical (unit-box) asset points (N, 3) to world: ``p + R (s ⊙ v)``."""
    v = np.asarray(canonical_points, dtype=np.float64)
    return state.center + (v * state.size) @ state.rotation.T


def solve_update_pose(state: PoseState, target: PoseState) -> tuple[dict, dict, dict]:
    """The exact inverse of Eq. 5: the ``(rotate, translate, scale)`` deltas taking ``state`` to ``target``.

    Angles are the ZXY Euler angles of ``R^T R*`` (degrees); ``δs = s*/s − 1``; ``δp = R*^T (p* − p) / s``.
    The deltas may exceed the action bounds; callers check.
    """
    from scipy.spatial.transform import Rotation  # local: keep `import gizmo_gym.pose` light

    rel = state.rotation.T @ target.rotation
    z, x, y = Rotation.from_matrix(rel).as_euler("ZXY", degrees=True)
    d_scale = target.size / state.size - 1.0
    d_trans = target.rotation.T @ (target.center - state.center) / state.size
    return (
        {"z": float(z), "x": float(x), "y": float(y)},
        dict(zip("xyz", map(float, d_trans))),
        dict(zip("xyz", map(float, d_scale))),
    )

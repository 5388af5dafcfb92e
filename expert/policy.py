"""The privileged expert of the paper (Sec. 2.3.4): oracle access to ``x*``, acts only through action text.

Repair order: rotation first, then translation and scale by residual magnitude. A dimension is
*active* while its residual, in the interface's units (degrees for rotation, fractions of the current
size for translation and scale), would not round to zero at two decimals. Before an ``update_pose``
turn the expert checks the 24 axis permutations; when one removes a large and unambiguous part of the
rotation residual it emits ``switch_obs`` and then that ``permute_axis``. Each ``update_pose`` fully
cancels the error on a sampled subset of the active dimensions, so trajectory lengths vary. For a
symmetric object it aims at the symmetry-equivalent target nearest to the current pose among those
with the same 3D box (the reward scores the box too, see ``gizmo_gym.metrics.box_symmetries``).

Every number comes from ``gizmo_gym.pose.solve_update_pose`` (the exact inverse of Eq. 5) and every
text from ``gizmo_gym.actions.format_action``: no second copy of the pose math or the grammar.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gizmo_gym.actions import PRECISION, PermuteAxis, Stop, SwitchObs, UpdatePose, format_action
from gizmo_gym.metrics import box_symmetries, rotation_error_deg
from gizmo_gym.pose import (
    AXIS_PERMUTATIONS,
    ROTATE_BOUND_DEG,
    SCALE_DELTA_MAX,
    SCALE_DELTA_MIN,
    TRANSLATE_BOUND,
    PoseState,
    apply_permute_axis,
    permutation_matrix,
    solve_update_pose,
)

__all__ = ["ExpertConfig", "ExpertPolicy", "active_dimensions", "nearest_symmetric_target", "residuals", "PRECISION"]



@dataclass
class ExpertConfig:
    """Knobs of the expert.

    Attributes:
        permute_min_residual_deg: consider a permutation only when the rotation error exceeds this.
        permute_min_gain_deg: the best permutation must remove at least this much rotation error.
        permute_margin_deg: ... and beat every other distinct outcome by this margin (unambiguous).
        joint_prob: probability that a rotation turn also corrects some translation/scale dimensions.
    """

    permute_min_residual_deg: float = 60.0
    permute_min_gain_deg: float = 40.0
    permute_margin_deg: float = 15.0
    joint_prob: float = 0.3


def nearest_symmetric_target(state: PoseState, target: PoseState, symmetry: dict | None) -> PoseState:
    """The target's symmetry-equivalent pose with the same box whose rotation is nearest to ``state``'s."""
    if not symmetry:
        return target
    best = min((target.rotation @ s for s in box_symmetries(symmetry, target.size)),
               key=lambda r: rotation_error_deg(state.rotation, r))
    return PoseState(center=target.center, rotation=best, size=target.size)


def residuals(state: PoseState, target: PoseState) -> dict[str, dict[str, float]]:
    """The interface-unit deltas that take ``state`` to ``target`` exactly (``solve_update_pose``)."""
    rot, trans, scale = solve_update_pose(state, target)
    return {"rotate": rot, "translate": trans, "scale": scale}


def active_dimensions(res: dict[str, dict[str, float]]) -> list[tuple[str, str, float]]:
    """The ``(field, axis, delta)`` of ``residuals`` that would not round to 0 at the interface's precision
    (``|delta| >= PRECISION``); the expert stops when there are none."""
    return [(f, k, v) for f, d in res.items() for k, v in d.items() if abs(v) >= PRECISION]


_BOUNDS = {"rotate": (-ROTATE_BOUND_DEG, ROTATE_BOUND_DEG), "translate": (-TRANSLATE_BOUND, TRANSLATE_BOUND), "scale": (SCALE_DELTA_MIN, SCALE_DELTA_MAX)}


def _clip(field: str, v: float) -> float:
    lo, hi = _BOUNDS[field]
    return float(min(max(v, lo), hi))


class ExpertPolicy:
    """The privileged expert. ``act(state, target, turns_left)`` returns one action text.

    It remembers only one thing between calls: after ``switch_obs`` the chosen permutation, emitted on
    the next call if the state is unchanged. Call ``reset()`` between episodes.

    Example:
        >>> import numpy as np
        >>> from gizmo_gym.pose import PoseState
        >>> x = PoseState(center=[0, 0, 0], rotation=np.eye(3), size=[1, 1, 1])
        >>> ExpertPolicy(seed=0).act(x, x, turns_left=12)
        '<stop>{}</stop>'
    """

    def __init__(self, seed: int = 0, config: ExpertConfig | None = None):
        self.config = config or ExpertConfig()
        self.rng = np.random.default_rng(seed)
        self._pending: tuple[PermuteAxis, np.ndarray] | None = None

    def reset(self, seed: int | None = None) -> None:
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        self._pending = None

    @property
    def pending_permutation(self) -> PermuteAxis | None:
        """The permutation chosen with the last ``switch_obs``, to be emitted next (None otherwise)."""
        return None if self._pending is None else self._pending[0]

    # -------------------------------------------------------------- decisions
    def best_permutation(self, state: PoseState, target: PoseState, symmetry: dict | None = None) -> PermuteAxis | None:
        """The permutation to apply now, or None when none removes a large, unambiguous part of the error.

        Errors are measured to the nearest box-preserving symmetric copy of the target."""
        cfg = self.config
        goals = [target.rotation @ s for s in box_symmetries(symmetry, target.size)]

        def err(r: np.ndarray) -> float:
            return min(rotation_error_deg(r, g) for g in goals)

        e0 = err(state.rotation)
        if e0 < cfg.permute_min_residual_deg:
            return None
        errs = np.array([err(state.rotation @ permutation_matrix(x, z)) for x, z in AXIS_PERMUTATIONS])
        i = int(np.argmin(errs))
        distinct = errs[errs > errs[i] + 1e-6]
        second = float(distinct.min()) if len(distinct) else np.inf
        if errs[i] > e0 - cfg.permute_min_gain_deg or second < errs[i] + cfg.permute_margin_deg:
            return None
        x, z = AXIS_PERMUTATIONS[i]
        if x == "x" and z == "z":
            return None
        return PermuteAxis(x=x, z=z)

    def plan_update(self, state: PoseState, target: PoseState, turns_left: int) -> UpdatePose | None:
        """The next ``update_pose`` (None when no dimension is active)."""
        res = residuals(state, target)
        active = active_dimensions(res)
        if not active:
            return None
        rot_active = any(f == "rotate" for f, _, _ in active)
        others = sorted([a for a in active if a[0] != "rotate"], key=lambda a: -abs(a[2]))
        if turns_left <= 2:  # this turn and a stop: correct everything now
            chosen = others
        elif rot_active:
            chosen = []
            if others and self.rng.random() < self.config.joint_prob:
                chosen = others[: int(self.rng.integers(1, len(others) + 1))]
        else:
            chosen = others[: int(self.rng.integers(1, len(others) + 1))]  # the largest residuals first
        fields: dict[str, dict[str, float]] = {}
        if rot_active or turns_left <= 2:
            fields["rotate"] = {k: _clip("rotate", v) for k, v in res["rotate"].items() if abs(v) >= PRECISION} or None
        for f, k, v in chosen:
            fields.setdefault(f, {})[k] = _clip(f, v)
        fields = {f: d for f, d in fields.items() if d}
        return UpdatePose(**fields) if fields else None

    def act_action(self, state: PoseState, target: PoseState, turns_left: int, symmetry: dict | None = None):
        """Like ``act`` but returns the typed action."""
        tgt = nearest_symmetric_target(state, target, symmetry)
        if self._pending is not None:
            perm, rot = self._pending
            self._pending = None
            if np.allclose(rot, state.rotation):
                return perm
        if turns_left >= 4:
            perm = self.best_permutation(state, tgt, symmetry)
            if perm is not None:
                self._pending = (perm, state.rotation.copy())
                return SwitchObs()
        upd = self.plan_update(state, tgt, turns_left)
        return Stop() if upd is None else upd

    def act(self, state: PoseState, target: PoseState, turns_left: int, symmetry: dict | None = None) -> str:
        """One action text for the current state (the env's parser accepts every one of them)."""
        return format_action(self.act_action(state, target, turns_left, symmetry))


def permuted(state: PoseState, action: PermuteAxis) -> PoseState:
    """``state`` after a permutation (for simulations in ``expert.inject``)."""
    return apply_permute_axis(state, action.x, action.z)

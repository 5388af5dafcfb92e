"""DART-style error injection (paper Sec. 2.3.4, "Error injection and recovery").

An ``InjectingExpert`` wraps the clean ``ExpertPolicy``. On some turns it replaces the clean action by a
corrupted one — an ``update_pose`` that under-corrects, overshoots, acts on the wrong axis, has a
flipped sign or swapped fields, or a wrong / skipped permutation after ``switch_obs``. A candidate is
kept only if a clean expert simulated from the state it produces still reaches the target (stops with
every dimension inactive) within the remaining turn budget. Kept injections are executed and stay in
the conversation with training weight 0; the expert's recovery turns that follow are supervised.

Simulations apply actions with ``gizmo_gym.actions.apply_action`` on the pose only (no rendering): the
same function the env's ``step`` uses.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from gizmo_gym.actions import Action, PermuteAxis, Stop, SwitchObs, UpdatePose, apply_action, format_action, parse_action
from gizmo_gym.errors import ActionError, PoseError
from gizmo_gym.pose import AXIS_PERMUTATIONS, PoseState

from expert.policy import ExpertPolicy, active_dimensions, nearest_symmetric_target, residuals

__all__ = ["InjectionConfig", "InjectingExpert", "UPDATE_ERRORS", "PERMUTATION_ERRORS", "corrupt_update", "simulate_expert"]

UPDATE_ERRORS = ("under_correction", "overshoot", "wrong_axis", "sign_flip", "swapped_fields")
PERMUTATION_ERRORS = ("wrong_permutation", "skipped_permutation")


@dataclass
class InjectionConfig:
    """How often and how errors are injected.

    Attributes:
        prob: probability of attempting an injection on an eligible turn.
        max_per_trajectory: at most this many kept injections per trajectory.
        min_turns_left: never inject with fewer turns left (the recovery needs room).
        kinds: error kinds to draw from (``UPDATE_ERRORS`` + ``PERMUTATION_ERRORS``).
        tries: candidates drawn per attempt before giving up on that turn.
    """

    prob: float = 0.35
    max_per_trajectory: int = 3
    min_turns_left: int = 5
    kinds: tuple[str, ...] = UPDATE_ERRORS + PERMUTATION_ERRORS
    tries: int = 4


def corrupt_update(action: UpdatePose, kind: str, rng: np.random.Generator) -> UpdatePose:
    """A corrupted copy of a clean ``update_pose`` (values may exceed bounds; the caller checks)."""
    fields = {f: dict(d) for f, d in (("rotate", action.rotate), ("translate", action.translate), ("scale", action.scale)) if d}
    names = list(fields)
    f = names[int(rng.integers(len(names)))]
    if kind == "under_correction":
        fields = {g: {k: v * rng.uniform(0.2, 0.7) for k, v in d.items()} for g, d in fields.items()}
    elif kind == "overshoot":
        fields = {g: {k: v * rng.uniform(1.4, 2.2) for k, v in d.items()} for g, d in fields.items()}
    elif kind == "sign_flip":
        k = list(fields[f])[int(rng.integers(len(fields[f])))]
        fields[f][k] = -fields[f][k]
    elif kind == "wrong_axis":
        keys = ("z", "x", "y") if f == "rotate" else ("x", "y", "z")
        k = list(fields[f])[int(rng.integers(len(fields[f])))]
        other = [q for q in keys if q != k]
        q = other[int(rng.integers(len(other)))]
        v = fields[f].pop(k)
        fields[f][q] = fields[f].get(q, 0.0) + v
    elif kind == "swapped_fields":
        if "translate" in fields or "scale" in fields:
            t, s = fields.pop("translate", None), fields.pop("scale", None)
            if s:
                fields["translate"] = s
            if t:
                fields["scale"] = t
        else:  # a pure rotation: its angles land in the translation field
            fields["translate"] = {k2: v / 90.0 for k2, v in zip("xyz", fields.pop("rotate").values())}
    else:
        raise ValueError(f"unknown update error kind {kind!r}")
    return UpdatePose(**{g: d for g, d in fields.items() if d})


def simulate_expert(state: PoseState, target: PoseState, turns_left: int, symmetry: dict | None, seed: int) -> tuple[bool, PoseState, int]:
    """Roll a clean expert out on the pose alone. Returns (reached: stopped with nothing active, final, turns)."""
    pol = ExpertPolicy(seed=seed)
    st = state
    for t in range(turns_left):
        a = pol.act_action(st, target, turns_left - t, symmetry)
        if isinstance(a, Stop):
            return True, st, t + 1
        st = apply_action(st, parse_action(format_action(a)))
    return False, st, turns_left


@dataclass
class InjectingExpert:
    """The expert with DART error injection. ``act`` returns ``(text, injected, log)``.

    ``log`` is None for clean turns, else ``{"kind", "turn", "clean", "injected"}``.
    """

    seed: int = 0
    config: InjectionConfig = field(default_factory=InjectionConfig)

    def __post_init__(self):
        self.rng = np.random.default_rng(self.seed)
        self.expert = ExpertPolicy(seed=int(self.rng.integers(2**31)))
        self.reset()

    def reset(self, seed: int | None = None) -> None:
        if seed is not None:
            self.rng = np.random.default_rng(seed)
            self.expert.reset(int(self.rng.integers(2**31)))
        else:
            self.expert.reset()
        self.n_injected = 0
        self.kind_counts = {k: 0 for k in self.config.kinds}
        self._last_injected_turn = -10
        self._turn = 0

    def _kind_order(self, eligible: list[str]) -> list[str]:
        # least-used kinds first (spread over kinds), random among ties
        return sorted(eligible, key=lambda k: (self.kind_counts[k], self.rng.random()))

    def act(self, state: PoseState, target: PoseState, turns_left: int, symmetry: dict | None = None) -> tuple[str, bool, dict | None]:
        turn = self._turn
        self._turn += 1
        pending = self.expert.pending_permutation  # chosen after switch_obs, about to be emitted
        clean = self.expert.act_action(state, target, turns_left, symmetry)
        cfg = self.config
        eligible_turn = (
            self.n_injected < cfg.max_per_trajectory
            and turns_left >= cfg.min_turns_left
            and turn - self._last_injected_turn >= 2
            and not isinstance(clean, (Stop, SwitchObs))
            and self.rng.random() < cfg.prob
        )
        if eligible_turn:
            if isinstance(clean, PermuteAxis) and pending is not None:
                kinds = [k for k in PERMUTATION_ERRORS if k in cfg.kinds]
            else:
                kinds = [k for k in UPDATE_ERRORS if k in cfg.kinds] if isinstance(clean, UpdatePose) else []
            for kind in self._kind_order(kinds)[: cfg.tries]:
                cand = self._candidate(kind, clean, state, target, symmetry)
                if cand is None:
                    continue
                try:
                    text = format_action(cand)
                    nxt = apply_action(state, parse_action(text))
                except (ActionError, PoseError):
                    continue
                ok, _, _ = simulate_expert(nxt, target, turns_left - 1, symmetry, seed=int(self.rng.integers(2**31)))
                if ok:
                    self.n_injected += 1
                    self.kind_counts[kind] += 1
                    self._last_injected_turn = turn
                    self.expert.reset()  # drop any pending permutation: the state moved off the plan
                    return text, True, {"kind": kind, "turn": turn, "clean": format_action(clean), "injected": text}
        return format_action(clean), False, None

    def _candidate(self, kind: str, clean: Action, state: PoseState, target: PoseState, symmetry) -> Action | None:
        rng = self.rng
        if kind in UPDATE_ERRORS:
            return corrupt_update(clean, kind, rng)
        if kind == "wrong_permutation":
            others = [p for p in AXIS_PERMUTATIONS if p != (clean.x, clean.z) and p != ("x", "z")]
            x, z = others[int(rng.integers(len(others)))]
            return PermuteAxis(x=x, z=z)
        if kind == "skipped_permutation":
            # ignore the permutation view: an update_pose that corrects only part of the rotation
            tgt = nearest_symmetric_target(state, target, symmetry)
            res = residuals(state, tgt)
            if not active_dimensions(res):
                return None
            frac = rng.uniform(0.2, 0.6)
            return UpdatePose(rotate={k: v * frac for k, v in res["rotate"].items()})
        raise ValueError(f"unknown error kind {kind!r}")

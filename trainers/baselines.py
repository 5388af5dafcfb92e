"""Baseline policies for evaluation, all behind the one policy interface of :mod:`trainers.policies`.

- :class:`NoopPolicy` stops at once: its score is the initializer's own score.
- :class:`RandomPolicy` sends random *valid* actions (``update_pose`` / ``permute_axis`` / ``switch_obs``
  with a small stop probability per turn), seeded per episode.
- :class:`ExpertBaseline` adapts the privileged expert (:class:`expert.policy.ExpertPolicy`): it reads the
  hidden target from ``env.unwrapped.task`` and is the upper bound of the interface.
- :class:`ICPPolicy` (:mod:`trainers.icp`, re-exported here): the classical geometric baseline, scaled ICP
  of the asset to the target's partial point cloud, then ``update_pose`` turns to the registered pose.

:func:`make_policy` turns a CLI name (``noop``, ``random``, ``expert``, ``icp``, ``icp-single``,
``hf:PATH``, ``openai:MODEL``) into a policy.
"""

from __future__ import annotations

import numpy as np

from gizmo_gym.actions import PermuteAxis, SwitchObs, UpdatePose, format_action
from gizmo_gym.pose import AXIS_PERMUTATIONS, PoseState
from trainers.icp import ICPConfig, ICPPolicy, Registration, register_asset, relabelled_starts, update_towards
from trainers.policies import Policy, PolicyError, PolicyInput

__all__ = [
    "BaselinePolicy", "NoopPolicy", "RandomPolicy", "ExpertBaseline", "ICPPolicy", "ICPConfig", "Registration",
    "register_asset", "relabelled_starts", "update_towards", "make_policy", "POLICY_NAMES",
]

#: Names accepted by :func:`make_policy` (plus ``hf:PATH`` and ``openai:MODEL``).
POLICY_NAMES = ("noop", "random", "expert", "icp", "icp-single")

_STOP = "<stop>{}</stop>"


class BaselinePolicy(Policy):
    """A policy that acts on ``info`` / ``env`` only and never looks at the images, so the evaluator may
    skip building the chat conversation and run the env at a small image size."""

    needs_images = False


class NoopPolicy(BaselinePolicy):
    """Stops at once: the final pose is the initial pose (the "before refinement" score)."""

    name = "noop"

    def act(self, obs: PolicyInput) -> str:
        return _STOP


class RandomPolicy(BaselinePolicy):
    """Random valid actions, seeded per episode by :meth:`reset`.

    Each turn: ``stop`` with probability ``stop_prob``; otherwise ``update_pose`` (``update_prob``), a random
    ``permute_axis`` or ``switch_obs`` (the rest, split evenly). An ``update_pose`` sets a random non-empty
    subset of rotate / translate / scale, every component uniform in ``±rot_deg``, ``±trans``, ``±scale``.

    Args:
        seed: default seed when ``reset`` gets none.
        stop_prob: per-turn stop probability.
        update_prob: per-turn ``update_pose`` probability.
        rot_deg: rotation range per Euler angle (degrees).
        trans: translation range per axis (fractions of the current size).
        scale: scale-delta range per axis.
    """

    name = "random"

    def __init__(self, seed: int = 0, stop_prob: float = 0.1, update_prob: float = 0.7, rot_deg: float = 20.0,
                 trans: float = 0.2, scale: float = 0.15):
        if not (0 <= stop_prob <= 1 and 0 <= update_prob <= 1 - stop_prob):
            raise PolicyError("stop_prob and update_prob must be probabilities with stop_prob + update_prob <= 1")
        self.seed, self.stop_prob, self.update_prob = seed, stop_prob, update_prob
        self.rot_deg, self.trans, self.scale = rot_deg, trans, scale
        self.rng = np.random.default_rng(seed)

    def reset(self, seed: int | None = None) -> None:
        self.rng = np.random.default_rng(self.seed if seed is None else seed)

    def act(self, obs: PolicyInput) -> str:
        u = self.rng.random()
        if u < self.stop_prob:
            return _STOP
        if u < self.stop_prob + self.update_prob:
            fields = {}
            pick = self.rng.random(3) < 0.5
            if not pick.any():
                pick[self.rng.integers(3)] = True
            for on, name, keys, r in zip(pick, ("rotate", "translate", "scale"), ("zxy", "xyz", "xyz"),
                                         (self.rot_deg, self.trans, self.scale)):
                if on:
                    fields[name] = {k: float(v) for k, v in zip(keys, self.rng.uniform(-r, r, 3))}
            return format_action(UpdatePose(**fields))
        if self.rng.random() < 0.5:
            x, z = AXIS_PERMUTATIONS[int(self.rng.integers(len(AXIS_PERMUTATIONS)))]
            return format_action(PermuteAxis(x=x, z=z))
        return format_action(SwitchObs())


class ExpertBaseline(BaselinePolicy):
    """The privileged expert (:class:`expert.policy.ExpertPolicy`) as a policy: reads the current pose from
    ``info["pose"]`` and the hidden target and symmetry from ``env.unwrapped.task``."""

    name = "expert"

    def __init__(self, seed: int = 0):
        from expert.policy import ExpertPolicy

        self.seed = seed
        self.expert = ExpertPolicy(seed=seed)

    def reset(self, seed: int | None = None) -> None:
        self.expert.reset(self.seed if seed is None else seed)

    def act(self, obs: PolicyInput) -> str:
        if obs.env is None:
            raise PolicyError("the expert is privileged: it needs PolicyInput.env")
        task = obs.env.unwrapped.task
        state = PoseState.from_dict(obs.info["pose"])
        return self.expert.act(state, task.target, int(obs.info["turns_left"]), task.symmetry)


def make_policy(name: str, seed: int = 0, max_new_tokens: int = 96) -> Policy:
    """A policy from its CLI name: ``noop``, ``random``, ``expert``, ``icp`` (multi-hypothesis),
    ``icp-single`` (from ``x0`` only), ``hf:PATH`` (:meth:`trainers.policies.VLMPolicy.from_pretrained`) or
    ``openai:MODEL`` (:class:`trainers.served.ServedPolicy`: ``OPENAI_BASE_URL`` / ``OPENAI_API_KEY``, the
    default :class:`trainers.served.ServedConfig`; ``trainers.evaluate`` runs it concurrently instead).

    Raises:
        PolicyError: an unknown name.
    """
    if name == "noop":
        return NoopPolicy()
    if name == "random":
        return RandomPolicy(seed=seed)
    if name == "expert":
        return ExpertBaseline(seed=seed)
    if name == "icp":
        return ICPPolicy(ICPConfig(seed=seed))
    if name == "icp-single":
        return ICPPolicy(ICPConfig(hypotheses="single", seed=seed))
    if name.startswith("hf:") and len(name) > 3:
        from trainers.policies import VLMPolicy

        return VLMPolicy.from_pretrained(name[3:], seed=seed, max_new_tokens=max_new_tokens)
    if name.startswith("openai:") and len(name) > 7:
        import os

        from trainers.served import ServedConfig, ServedPolicy

        return ServedPolicy(name[7:], ServedConfig(base_url=os.environ.get("OPENAI_BASE_URL") or None), seed=seed)
    raise PolicyError(f"unknown policy {name!r}; expected one of {list(POLICY_NAMES)}, hf:PATH or openai:MODEL")

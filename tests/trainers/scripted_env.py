"""A scripted stand-in for ``GizmoPlacement-v0`` in the GRPO rollout loop: known rewards, whatever the policy writes.

``ScriptedEnvFactory(plan, k)`` is a zero-argument env factory for groups of ``k`` rollouts. The i-th env it
makes serves rollout slot ``i`` of every batch (the trainer keeps a pool and hands env ``i`` to rollout
``i``), so ``i % k`` is the rollout's index inside its group. ``plan(seed, j, history)`` decides the episode
of rollout ``j`` of the task ``seed`` and returns ``(turns, reward, long_prompt_turn)``: the episode ends
after ``turns`` actions with ``reward``; if ``long_prompt_turn`` is a turn number, the observation after that
many actions carries a long prompt (to outgrow a token budget). ``history`` is the list of ``(slot, seed)``
resets made before this one by every env of the factory. Each observation has one 56 px image, with the
real env's ``prompt`` / ``images`` / ``image_valid`` keys. ``window`` is the envs' ``image_history`` (images of only
the newest N observations in the conversation, as the real env's option).
"""

from __future__ import annotations

import numpy as np

LONG_PROMPT = "Turn note: " + " ".join(f"w{i}" for i in range(300))


class ScriptedEnv:
    """One env of the pool: the reset/step/``conversation``/``unwrapped.task`` surface the GRPO rollout loop uses."""

    def __init__(self, slot: int, factory: "ScriptedEnvFactory"):
        self.slot, self.factory = slot, factory
        self.unwrapped = self
        self.task = None
        self.image_history = factory.window

    def _obs(self) -> dict:
        long = self.plan[2] is not None and self.turn == self.plan[2]
        text = LONG_PROMPT if long else f"Turn {self.turn + 1} of {self.plan[0]}."
        img = np.full((1, 56, 56, 3), (37 * self.slot + 11 * self.turn) % 256, dtype=np.uint8)
        return {"prompt": text, "images": img, "image_valid": np.array([True])}

    def reset(self, seed=None, options=None):
        history = list(self.factory.resets)
        self.factory.resets.append((self.slot, seed))
        self.task = options["task"] if options and "task" in options else ("scripted task", seed)
        self.turn = 0
        self.plan = self.factory.plan(seed, self.slot % self.factory.k, history)
        return self._obs(), {}

    def conversation(self, observations, actions, *, train=None, as_pil=True):
        """The real env's conversation builder, with its default options."""
        from gizmo_gym.conversation import build_conversation

        return build_conversation(observations, actions, train=train, as_pil=as_pil, max_image_turns=self.image_history)

    def step(self, text: str):
        self.turn += 1
        done = self.turn >= self.plan[0]
        info = {"action": {"valid": True, "name": "stop" if done else "update_pose"}}
        return self._obs(), (self.plan[1] if done else 0.0), done, False, info


class ScriptedEnvFactory:
    """Makes env ``i`` for rollout slot ``i`` and records every reset as ``(slot, seed)`` in ``resets``."""

    def __init__(self, plan, k: int, window: int | None = None):
        self.plan, self.k, self.window = plan, k, window
        self.resets: list[tuple[int, int]] = []
        self.made = 0

    def __call__(self) -> ScriptedEnv:
        self.made += 1
        return ScriptedEnv(self.made - 1, self)

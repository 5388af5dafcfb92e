"""A scripted warm-up conversation set from the env, for the CPU demo of SFT -> GRPO.

A random-init model never emits a valid action, so GRPO needs an SFT warm start. The real warm start is the
expert data of ``python -m expert.generate``; this module makes a small stand-in straight from
``GizmoPlacement-v0`` for the tiny demo: each episode takes a random number of small random ``update_pose``
edits (written by ``gizmo_gym.actions.format_action``) and then ``stop``, and is recorded with the env's
own conversation builder. A policy fine-tuned on it writes valid actions and mixes "stop now" with
"edit, then stop", so GRPO has something to rank: on the easy task variant (initial pose already in the
success band) stopping at once keeps the reward and edits usually lose it. It teaches syntax, not placement.
"""

from __future__ import annotations

import random
from dataclasses import dataclass

from gizmo_gym.actions import Stop, UpdatePose, format_action


@dataclass
class ScriptedWarmup:
    """How ``trainers.sft`` builds its dataset when ``dataset`` does not exist yet (CPU demo only)."""

    episodes: int = 64
    """Episodes to record."""
    max_edits: int = 2
    """Each episode makes 0..max_edits random edits before ``stop`` (uniform)."""
    max_rotate_deg: float = 8.0
    """Bound of the random rotation deltas."""
    max_translate: float = 0.1
    """Bound of the random translation deltas (fraction of the size)."""
    task_config: str | None = None
    """Task-generation YAML for the env (``None``: the env's default)."""
    initializer: str | None = "sam3d"
    """Initial-pose distribution."""
    image_size: int = 112
    """Image side."""
    ortho: bool = False
    """Orthographic views (off keeps the tiny demo's context short)."""
    seed: int = 0
    """Seed of tasks and edits."""
    system_prompt: str | None = None
    """Conversation system prompt (``None``: the env's ``SYSTEM_PROMPT``); must match the GRPO config's."""


def _random_edit(rng: random.Random, cfg: ScriptedWarmup) -> str:
    fields = {}
    while not fields:
        if rng.random() < 0.6:
            fields["rotate"] = {rng.choice("zxy"): round(rng.uniform(-cfg.max_rotate_deg, cfg.max_rotate_deg), 2)}
        if rng.random() < 0.5:
            fields["translate"] = {rng.choice("xyz"): round(rng.uniform(-cfg.max_translate, cfg.max_translate), 2)}
    return format_action(UpdatePose(**fields))


def scripted_warmup_dataset(cfg: ScriptedWarmup):
    """Record ``cfg.episodes`` scripted episodes as a ``datasets.Dataset`` (``messages``, ``images``, metadata)."""
    import gymnasium as gym
    from datasets import Dataset

    import gizmo_gym  # noqa: F401
    from gizmo_gym.conversation import build_conversation

    kwargs = dict(initializer=cfg.initializer, max_turns=cfg.max_edits + 1, image_size=cfg.image_size,
                  ortho=cfg.ortho)
    if cfg.task_config:
        kwargs["task_config"] = cfg.task_config
    env = gym.make("GizmoPlacement-v0", **kwargs)
    rng = random.Random(cfg.seed)
    rows = []
    for ep in range(cfg.episodes):
        obs, _ = env.reset(seed=cfg.seed * 100_003 + ep)
        n_edits = rng.randint(0, cfg.max_edits)
        actions = [_random_edit(rng, cfg) for _ in range(n_edits)] + [format_action(Stop())]
        observations, reward = [obs], 0.0
        for t, text in enumerate(actions):
            obs, reward, terminated, truncated, info = env.step(text)
            if terminated or truncated:
                actions = actions[: t + 1]
                break
            observations.append(obs)
        kwargs = {} if cfg.system_prompt is None else {"system_prompt": cfg.system_prompt}
        conv = build_conversation(observations, actions, **kwargs)
        rows.append({**conv, "final_reward": float(reward), "n_edits": len(actions) - 1})
    env.close()
    return Dataset.from_list(rows)

"""A scripted warm-up conversation set from the env, for the CPU demo of SFT -> GRPO.

A random-init model never emits a valid action, so GRPO needs an SFT warm start. The real warm start is the
expert data of ``python -m expert.generate``; this module makes a small stand-in straight from
``GizmoPlacement-v0`` for the tiny demo: each episode takes a random number of small random ``update_pose``
edits (written by ``gizmo_gym.actions.format_action``) and then ``stop``, and is recorded with the env's
own conversation builder. The env is built by ``gizmo_gym.env_config.make_env`` from the nested ``env:``
options. A policy fine-tuned on it writes valid actions and mixes "stop now" with
"edit, then stop", so GRPO has something to rank: on the easy task variant (initial pose already in the
success band) stopping at once keeps the reward and edits usually lose it. It teaches syntax, not placement.
"""

from __future__ import annotations

import random
from dataclasses import dataclass, field

from gizmo_gym.actions import Stop, UpdatePose, format_action
from gizmo_gym.env_config import EnvConfig, make_env
from gizmo_gym.errors import ConfigError

EPISODE_SEED_STRIDE = 100_003
"""Episode ``i`` of warm-up seed ``s`` resets the env with seed ``s * EPISODE_SEED_STRIDE + i``."""


@dataclass(frozen=True)
class WarmupEnvConfig(EnvConfig):
    """The recording env: :class:`gizmo_gym.env_config.EnvConfig` (every option is documented there) with the
    tiny demo's defaults below."""

    initializer: str | None = "sam3d"
    """Initial-pose distribution."""
    max_turns: int = 3
    """Turn budget; an episode makes 0 .. ``max_turns - 1`` random edits (uniform), then ``stop``."""
    image_size: int = 112
    """Image side."""
    ortho: bool = False
    """Orthographic views (off keeps the tiny demo's context short)."""


@dataclass
class ScriptedWarmup:
    """How ``trainers.sft`` builds its dataset when ``dataset`` does not exist yet (CPU demo only)."""

    episodes: int = 64
    """Episodes to record."""
    env: WarmupEnvConfig = field(default_factory=WarmupEnvConfig)
    """The env's options (``task_config``, ``initializer``, ``max_turns``, ``image_size``, ``ortho``, ...)."""
    max_rotate_deg: float = 8.0
    """Bound of the random rotation deltas."""
    max_translate: float = 0.1
    """Bound of the random translation deltas (fraction of the size)."""
    seed: int = 0
    """Seed of tasks and edits."""
    system_prompt: str | None = None
    """Older spelling of ``env.system_prompt`` (``None``: the env's); must match the GRPO config's."""

    def __post_init__(self):
        if self.system_prompt is not None:
            if self.env.system_prompt not in (None, self.system_prompt):
                raise ConfigError("scripted_warmup: system_prompt and env.system_prompt differ; set only env.system_prompt")
            self.env = self.env.replace(system_prompt=self.system_prompt)

    @property
    def max_edits(self) -> int:
        """Most random edits in one episode (``env.max_turns - 1``; the last turn is ``stop``)."""
        return self.env.max_turns - 1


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
    from datasets import Dataset

    env = make_env(cfg.env)
    rng = random.Random(cfg.seed)
    rows = []
    for ep in range(cfg.episodes):
        obs, _ = env.reset(seed=cfg.seed * EPISODE_SEED_STRIDE + ep)
        n_edits = rng.randint(0, cfg.max_edits)
        actions = [_random_edit(rng, cfg) for _ in range(n_edits)] + [format_action(Stop())]
        observations, reward = [obs], 0.0
        for t, text in enumerate(actions):
            obs, reward, terminated, truncated, info = env.step(text)
            if terminated or truncated:
                actions = actions[: t + 1]
                break
            observations.append(obs)
        conv = env.unwrapped.conversation(observations, actions)
        rows.append({**conv, "final_reward": float(reward), "n_edits": len(actions) - 1})
    env.close()
    return Dataset.from_list(rows)

"""``GizmoPlacement-v0`` as a SkyRL-Gym text environment (``pip install 'gizmo-gym[skyrl]'``).

Importing this module registers :data:`SKYRL_ENV_ID` (``"gizmo_placement"``) with ``skyrl_gym``'s registry;
SkyRL's generator then builds one env per trajectory as
``skyrl_gym.make("gizmo_placement", env_config=..., extras=...)``::

    import skyrl_gym
    import gizmo_gym.integrations.skyrl  # registers "gizmo_placement"

    env = skyrl_gym.make("gizmo_placement", env_config={"image_size": 224}, extras={"task": 3, "seed": 3})
    chat, meta = env.init([])            # [system message, first user message], {"info": reset info}
    out = env.step("<stop>{}</stop>")    # {"observations": [], "reward": <Eq. 7>, "done": True, "metadata": {...}}

* ``env_config``: the env's options, the fields of :class:`gizmo_gym.EnvConfig` (a dict or omegaconf
  ``DictConfig``; SkyRL's generator passes ``environment.skyrl_gym.gizmo_placement``, or ``{}`` where its config
  has no such block), laid over the defaults given to :func:`register` (none for the import's registration).
  Unknown keys raise ``ConfigError``. ``image_history`` must stay ``None``: SkyRL appends each observation to
  the chat history, and an env cannot take images out of earlier turns.
* ``extras`` (SkyRL: the dataset row's columns other than ``prompt`` and ``env_class``): ``task``, the env's
  ``reset(options={"task": ...})`` (a generator seed, a task index or a task id), and ``seed``, its
  ``reset(seed=...)``; both may be missing or None (drawn). SkyRL's generator also writes ``max_turns``
  (``generator.max_turns``): it must equal the env's ``max_turns``, which decides the episode. Other keys
  are ignored.

Messages are OpenAI chat messages: each content is the turn text followed by one
``{"type": "image_url", "image_url": {"url": "data:image/png;base64,..."}}`` part per image, SkyRL's VLM
format (lossless PNG, so a decoded part is exactly the env's image). The text and the images come from
``env.conversation``, the conversation builder of the expert data, SFT, GRPO and evaluation. ``init`` ignores
the dataset row's prompt: the env writes the system prompt and the first observation itself. ``step`` sends
the action text to the env verbatim and returns the env's reward (0 until the last step, then Eq. 7) and
``done = terminated or truncated``; the next observation comes as one user message, none once done (as in
SkyRL's own envs). ``metadata`` holds the env's ``info`` and the ``terminated`` / ``truncated`` flags.

One thread per process: ``gizmo_gym.render`` draws on one OpenGL context per process, usable only from the thread
that created it, so every ``GizmoSkyRLEnv`` of a process must be built and called from one thread; a call from
another thread raises ``RuntimeError``. With SkyRL set ``environment.skyrl_gym.max_env_workers=0`` (its generator
then calls ``init`` / ``step`` on its event-loop thread instead of a thread pool).
"""

from __future__ import annotations

import functools
import threading
from typing import Any, Mapping, Sequence

import numpy as np

try:
    import skyrl_gym
    from omegaconf import DictConfig, OmegaConf
    from skyrl_gym.envs.base_text_env import BaseTextEnv, BaseTextEnvStepOutput
    from skyrl_gym.envs.registration import deregister
except ImportError as e:  # pragma: no cover - the message is the point
    raise ImportError(f"gizmo_gym.integrations.skyrl needs skyrl-gym ({e}): pip install 'gizmo-gym[skyrl]'") from e

from gizmo_gym.config import check_int, from_dict
from gizmo_gym.conversation import image_data_url, openai_messages
from gizmo_gym.env_config import EnvConfig, make_env
from gizmo_gym.errors import ConfigError

__all__ = ["SKYRL_ENV_ID", "GizmoSkyRLEnv", "env_config_from", "image_part", "openai_message", "register"]

SKYRL_ENV_ID = "gizmo_placement"
"""The id this module registers with ``skyrl_gym`` (SkyRL: ``environment.env_class=gizmo_placement``)."""

_thread: int | None = None
"""``threading.get_ident()`` of the thread the process's envs run on (set by the first env call)."""


def _check_thread() -> None:
    global _thread
    me = threading.get_ident()
    if _thread is None:
        _thread = me
    elif me != _thread:
        raise RuntimeError(
            f"GizmoSkyRLEnv called from thread {threading.current_thread().name!r}, but this process's envs run on "
            f"thread id {_thread}: GizmoPlacement-v0 renders on one OpenGL context per process, usable only from the "
            "thread that created it. Call every env from one thread; with SkyRL set environment.skyrl_gym.max_env_workers=0")


def image_part(image: np.ndarray) -> dict:
    """An OpenAI ``image_url`` content part holding ``image`` (uint8 HxWx3) as a base64 PNG data URI."""
    return {"type": "image_url", "image_url": {"url": image_data_url(image)}}


def openai_message(message: Mapping, images: Sequence[np.ndarray]) -> dict:
    """One message of ``gizmo_gym.conversation.build_conversation`` (``{"type": "image"}`` placeholders) as an
    OpenAI chat message: its text parts kept, its placeholders filled from ``images`` in order
    (``gizmo_gym.conversation.openai_messages``).

    Raises:
        ValueError: ``images`` does not hold one image per placeholder.
    """
    return openai_messages([message], images, text_as_string=False)[0]


def _plain(env_config: Mapping | None) -> dict:
    if env_config is None:
        return {}
    return OmegaConf.to_container(env_config, resolve=True) if isinstance(env_config, DictConfig) else dict(env_config)


def env_config_from(env_config: EnvConfig | Mapping | None, defaults: Mapping | None = None) -> EnvConfig:
    """The checked :class:`EnvConfig` of SkyRL's ``env_config`` laid over ``defaults`` (both None: the
    EnvConfig defaults; an ``EnvConfig`` is taken whole).

    Raises:
        ConfigError: an unknown option, a value out of range, or ``image_history`` set.
    """
    if isinstance(env_config, EnvConfig):
        cfg = env_config
    else:
        cfg = from_dict(EnvConfig, {**_plain(defaults), **_plain(env_config)}, prefix="env.")
    cfg.validate()
    if cfg.image_history is not None:
        raise ConfigError(f"env.image_history: expected null with skyrl_gym, got {cfg.image_history!r} (SkyRL appends "
                          "every observation to the chat history; an env cannot take images out of earlier turns)")
    return cfg


class GizmoSkyRLEnv(BaseTextEnv):
    """One ``GizmoPlacement-v0`` episode per ``init``, in SkyRL-Gym's ``BaseTextEnv`` API (module docstring).

    Attributes:
        env: the wrapped Gymnasium env (``make_env(config)``); ``env.unwrapped`` is the ``GizmoPlacementEnv``.
        config: its :class:`EnvConfig`.
        observations, actions: the episode so far (the env's observation dicts and the action texts).
    """

    def __init__(self, env_config: EnvConfig | Mapping | None = None, extras: Mapping[str, Any] | None = None, *,
                 defaults: Mapping | None = None):
        _check_thread()
        super().__init__()
        self.config = env_config_from(env_config, defaults)
        extras = dict(extras or {})
        self.task = extras.get("task")
        self.seed = None if extras.get("seed") is None else check_int("extras.seed", extras["seed"], 0)
        if extras.get("max_turns") is not None and extras["max_turns"] != self.config.max_turns:
            raise ConfigError(f"extras.max_turns (SkyRL: generator.max_turns) is {extras['max_turns']!r} but env.max_turns "
                              f"is {self.config.max_turns}: set both to the same turn budget")
        self.max_turns = self.config.max_turns
        self.env = make_env(self.config)
        self.observations: list[dict] = []
        self.actions: list[str] = []
        self._infos: list[dict] = []
        self._last: dict | None = None

    def init(self, prompt: Any = None) -> tuple[list[dict], dict]:
        """Reset the env (``extras`` ``task`` / ``seed``) and return ``([system, user], {"info": reset info})``.
        ``prompt`` (the dataset row's) is not used."""
        _check_thread()
        options = None if self.task is None else {"task": self.task}
        obs, info = self.env.reset(seed=self.seed, options=options)
        self.observations, self.actions, self._infos, self._last, self.turns = [obs], [], [], None, 0
        conv = self.env.unwrapped.conversation(self.observations, [], as_pil=False)
        system, user = conv["messages"]
        return [openai_message(system, []), openai_message(user, conv["images"])], {"info": info}

    def step(self, action: str) -> BaseTextEnvStepOutput:
        """Send ``action`` to the env verbatim; return the next observation (none once done), the env's reward,
        ``done = terminated or truncated`` and ``metadata = {"info", "terminated", "truncated"}``."""
        _check_thread()
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.turns += 1
        self.actions.append(action)
        self.observations.append(obs)
        self._infos.append(info)
        done = bool(terminated or truncated)
        self._last = {"reward": float(reward), "terminated": bool(terminated), "truncated": bool(truncated)}
        observations = []
        if not done:
            conv = self.env.unwrapped.conversation(self.observations, self.actions, as_pil=False)
            user = conv["messages"][-1]
            n = sum(p["type"] == "image" for p in user["content"])
            observations = [openai_message(user, conv["images"][len(conv["images"]) - n:])]
        return BaseTextEnvStepOutput(observations=observations, reward=float(reward), done=done,
                                     metadata={"info": info, "terminated": bool(terminated), "truncated": bool(truncated)})

    def get_metrics(self) -> dict[str, float]:
        """The episode so far, for SkyRL's logs (averaged over episodes by ``aggregate_metrics``): ``turns``,
        ``reward`` (the last step's), ``stopped`` / ``truncated`` (0 or 1), ``invalid_actions`` and the last
        step's ``giou_3d`` and ``rotation_error_deg``. Empty before the first step."""
        if self._last is None:
            return {}
        last = self._infos[-1]
        return {"turns": float(self.turns), "reward": self._last["reward"],
                "stopped": float(last["action"]["name"] == "stop" and last["action"]["valid"]),
                "truncated": float(self._last["truncated"]),
                "invalid_actions": float(sum(not i["action"]["valid"] for i in self._infos)),
                "giou_3d": float(last["metrics"]["giou_3d"]),
                "rotation_error_deg": float(last["metrics"]["rotation_error_deg"])}

    def close(self) -> None:
        """Close the wrapped env (its renderer's GL resources)."""
        _check_thread()
        self.env.close()


def register(env_id: str = SKYRL_ENV_ID, env_config: Mapping | None = None) -> None:
    """Register :class:`GizmoSkyRLEnv` with ``skyrl_gym`` under ``env_id`` (done for :data:`SKYRL_ENV_ID`, without
    defaults, on import).

    Args:
        env_id: the registry id (SkyRL's ``env_class``).
        env_config: default env options of every env made under ``env_id``; the ``env_config`` given to ``make``
            overrides them key by key. For a SkyRL config without an ``environment.skyrl_gym.<env_id>`` block,
            call this in the training entrypoint. None: no defaults, and an id already registered is kept as is.

    Raises:
        ConfigError: ``env_config`` is not a valid set of env options.
    """
    if env_config is None and env_id in skyrl_gym.registry:
        return
    entry: Any = f"{__name__}:GizmoSkyRLEnv"
    if env_config is not None:
        defaults = _plain(env_config)
        env_config_from(defaults)  # checked now (before a registration is replaced), not at the first episode
        entry = functools.partial(GizmoSkyRLEnv, defaults=defaults)
    if env_id in skyrl_gym.registry:
        deregister(env_id)
    skyrl_gym.register(id=env_id, entry_point=entry)


register()

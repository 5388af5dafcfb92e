"""One policy interface for GRPO rollouts and evaluation, and the transformers VLM policy.

A policy sees a :class:`PolicyInput` — the chat conversation so far (``messages`` in the env's format, ending
with the latest user turn), the images that fill its ``{"type": "image"}`` parts in order, the env's last
``info``, and, for privileged policies only, the env itself — and returns one action text per turn::

    policy.reset(seed)
    text = policy.act(PolicyInput(messages, images, info, env))

Every policy fits this: a scripted replay (:class:`ScriptedPolicy`), the privileged expert or ICP (they read
``env.unwrapped.task`` / ``info["pose"]`` and ignore the images), and :class:`VLMPolicy`, which renders the
conversation with :data:`trainers.chat.CHAT_TEMPLATE` and samples (or decodes greedily) one turn with a
per-turn token cap through :func:`trainers.generation.generate_turns` (the token-level core it shares with
the GRPO rollouts). ``act_batch`` runs several conversations at once (the VLM batches them). Nothing here
parses actions: validity is the env's call (``gizmo_gym.actions.parse_action``).

``Generation``, ``PolicyError``, ``encode_text`` and ``generate_turns`` live in :mod:`trainers.generation`
and are re-exported here.
"""

from __future__ import annotations

import abc
import random
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from trainers.generation import Generation, PolicyError, encode_text, generate_turns

__all__ = ["Generation", "Policy", "PolicyError", "PolicyInput", "ScriptedPolicy", "VLMPolicy", "encode_text",
           "generate_turns"]


@dataclass
class PolicyInput:
    """What a policy sees at one turn."""

    messages: list[dict]
    """Conversation so far in the env's chat format; the last message is the current user turn."""
    images: list = field(default_factory=list)
    """PIL images filling the ``{"type": "image"}`` parts of ``messages`` in order."""
    info: dict = field(default_factory=dict)
    """The env's ``info`` from the last ``reset`` / ``step``."""
    env: Any = None
    """The env, for privileged policies (expert, ICP); a VLM policy must not read it."""


class Policy(abc.ABC):
    """Base class: ``reset(seed)`` once per episode, then ``act(PolicyInput) -> str`` once per turn."""

    name: str = "policy"

    def reset(self, seed: int | None = None) -> None:
        """Start a new episode (re-seed any randomness)."""

    @abc.abstractmethod
    def act(self, obs: PolicyInput) -> str:
        """One action text for the current turn."""

    def act_batch(self, observations: Sequence[PolicyInput]) -> list[str]:
        """One action text per conversation (default: :meth:`act` on each)."""
        return [self.act(o) for o in observations]


class ScriptedPolicy(Policy):
    """Replays a fixed list of action texts, then ``fallback`` (default ``<stop>{}</stop>``) forever.

    Args:
        actions: the texts to emit, turn by turn (they are sent to the env verbatim).
        fallback: the text after the script is exhausted.
    """

    name = "scripted"

    def __init__(self, actions: Sequence[str], fallback: str = "<stop>{}</stop>"):
        self.actions = list(actions)
        self.fallback = fallback
        self._turn = 0

    def reset(self, seed: int | None = None) -> None:
        self._turn = 0

    def act(self, obs: PolicyInput) -> str:
        text = self.actions[self._turn] if self._turn < len(self.actions) else self.fallback
        self._turn += 1
        return text


class VLMPolicy(Policy):
    """A transformers VLM as a GizmoAct policy.

    Args:
        model: the model (e.g. from :func:`trainers.models.load_model`), or ``None`` with ``path``.
        processor: its processor (e.g. :func:`trainers.models.load_processor`).
        do_sample: sample at ``temperature`` (``True``) or decode greedily.
        temperature: sampling temperature (0.7 in the paper's rollouts).
        top_p: nucleus threshold.
        max_new_tokens: per-turn token cap (an action is < 200 tokens; a random model never stops).
        seed: torch seed set at every :meth:`reset` when sampling.
    """

    name = "vlm"

    def __init__(self, model, processor, do_sample: bool = False, temperature: float = 0.7, top_p: float = 1.0,
                 max_new_tokens: int = 96, seed: int = 0):
        if max_new_tokens < 1:
            raise PolicyError("max_new_tokens must be positive")
        self.model, self.processor = model, processor
        self.do_sample, self.temperature, self.top_p = do_sample, temperature, top_p
        self.max_new_tokens = max_new_tokens
        self.seed = seed
        self._image_cache: dict = {}

    @classmethod
    def from_pretrained(cls, path: str, **kwargs) -> VLMPolicy:
        """Load a checkpoint (hub id, directory or ``tiny:DIR``) and wrap it."""
        from trainers.models import load_model, load_processor

        model = load_model(path)
        model.eval()
        return cls(model, load_processor(path), **kwargs)

    def reset(self, seed: int | None = None) -> None:
        import torch

        self._image_cache = {}
        if self.do_sample:
            torch.manual_seed(self.seed if seed is None else seed)
            random.seed(self.seed if seed is None else seed)

    def context_ids(self, messages: list[dict], images: list) -> list[int]:
        """Token ids of a conversation rendered with the chat template plus the assistant generation prompt,
        each image placeholder expanded to the image's token count."""
        text = self.processor.apply_chat_template(messages, tokenize=False, add_generation_prompt=True)
        return encode_text(self.processor, text, images)

    def generate(self, observations: Sequence[PolicyInput]) -> list[Generation]:
        """Generate one turn for each conversation (token ids, sampler log-probs, text)."""
        contexts = [self.context_ids(o.messages, list(o.images)) for o in observations]
        return generate_turns(self.model, self.processor, contexts, [list(o.images) for o in observations],
                              self.max_new_tokens, self.do_sample, self.temperature, self.top_p,
                              image_cache=self._image_cache)

    def act(self, obs: PolicyInput) -> str:
        return self.generate([obs])[0].text

    def act_batch(self, observations: Sequence[PolicyInput]) -> list[str]:
        return [g.text for g in self.generate(observations)]

"""One policy interface for GRPO rollouts and evaluation, and the transformers VLM policy.

A policy sees a :class:`PolicyInput` — the chat conversation so far (``messages`` in the env's format, ending
with the latest user turn), the images that fill its ``{"type": "image"}`` parts in order, the env's last
``info``, and, for privileged policies only, the env itself — and returns one action text per turn::

    policy.reset(seed)
    text = policy.act(PolicyInput(messages, images, info, env))

Every policy fits this: a scripted replay (:class:`ScriptedPolicy`), the privileged expert or ICP (they read
``env.unwrapped.task`` / ``info["pose"]`` and ignore the images), and :class:`VLMPolicy`, which renders the
conversation with :data:`trainers.chat.CHAT_TEMPLATE` and samples (or decodes greedily) one turn with a
per-turn token cap. ``act_batch`` runs several conversations at once (the VLM batches them).

:func:`generate_turns` is the token-level core shared with ``trainers.grpo``: it continues given token
sequences (with their images) by one turn and returns the new token ids, the sampler's log-probs of them
(what TIS needs) and the decoded text. Nothing here parses actions: validity is the env's call
(``gizmo_gym.actions.parse_action``).
"""

from __future__ import annotations

import abc

import random
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from gizmo_gym.errors import GizmoError


class PolicyError(GizmoError, ValueError):
    """A policy used with inputs it cannot act on (e.g. images that do not match the image parts)."""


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


@dataclass
class Generation:
    """One generated turn."""

    token_ids: list[int]
    """New tokens, including the end-of-turn token when the model emitted it."""
    logprobs: list[float]
    """Sampler log-probability of each new token under the distribution it was drawn from (after
    temperature / top-k / top-p); for greedy decoding, of the untempered distribution."""
    text: str
    """Decoded text without special tokens (what goes to ``env.step``)."""
    finished: bool
    """Whether the model ended the turn itself (end-of-turn token) rather than hitting the token cap."""


def encode_text(processor, text: str, images: list) -> list[int]:
    """Token ids of rendered chat text whose image placeholders are expanded for ``images`` (in order)."""
    if images:
        return processor(text=[text], images=list(images), add_special_tokens=False)["input_ids"][0]
    return processor.tokenizer(text, add_special_tokens=False)["input_ids"]


def _image_inputs(processor, images: list, cache: dict | None):
    """Pixel rows and grid of a list of images, memoised per image object in ``cache``."""
    import torch

    rows, grids = [], []
    for img in images:
        key = id(img)
        if cache is not None and key in cache:
            pv, grid = cache[key][1], cache[key][2]
        else:
            out = processor.image_processor(images=[img], return_tensors="pt")
            pv, grid = out["pixel_values"], out["image_grid_thw"]
            if cache is not None:
                cache[key] = (img, pv, grid)  # keep img alive so its id() stays unique
        rows.append(pv)
        grids.append(grid)
    return torch.cat(rows), torch.cat(grids)


def generate_turns(model, processor, contexts: Sequence[Sequence[int]], images: Sequence[list],
                   max_new_tokens: int, do_sample: bool = True, temperature: float = 0.7, top_p: float = 1.0,
                   top_k: int = 0, image_cache: dict | None = None, generation_config=None) -> list[Generation]:
    """Continue each token sequence by one assistant turn.

    Args:
        model: a transformers image-text-to-text model.
        processor: its processor (tokenizer + image processor).
        contexts: per conversation, the token ids so far, ending with the assistant generation prompt.
        images: per conversation, every image whose placeholder occurs in its context, in order.
        max_new_tokens: the per-turn token cap.
        do_sample: sample (``True``) or decode greedily.
        temperature: sampling temperature.
        top_p: nucleus threshold (1.0 disables).
        top_k: top-k (0 disables; transformers' own default would be 50, which TIS would then have to undo).
        image_cache: optional dict reused across turns so each image is preprocessed once.
        generation_config: a ready ``GenerationConfig`` (overrides the sampling arguments; max_new_tokens
            still applies).

    Returns:
        One :class:`Generation` per context.
    """
    import torch
    from transformers import GenerationConfig

    if len(contexts) != len(images):
        raise PolicyError(f"{len(contexts)} contexts but {len(images)} image lists")
    if not contexts:
        return []
    tok = processor.tokenizer
    image_token_id = model.config.image_token_id
    end_ids = {tok.eos_token_id, tok.convert_tokens_to_ids("<|im_end|>")}
    pad_id = tok.pad_token_id
    width = max(len(c) for c in contexts)
    input_ids = torch.full((len(contexts), width), pad_id, dtype=torch.long)
    attention = torch.zeros((len(contexts), width), dtype=torch.long)
    for i, ctx in enumerate(contexts):  # left padding
        input_ids[i, width - len(ctx):] = torch.tensor(list(ctx), dtype=torch.long)
        attention[i, width - len(ctx):] = 1
    inputs = {"input_ids": input_ids, "attention_mask": attention}
    flat = [img for imgs in images for img in imgs]
    n_placeholders = int((input_ids == image_token_id).sum())
    if flat:
        pv, grid = _image_inputs(processor, flat, image_cache)
        merge = getattr(processor.image_processor, "merge_size", 2) ** 2
        if int(grid.prod(-1).sum()) // merge != n_placeholders:
            raise PolicyError(f"{len(flat)} images give {int(grid.prod(-1).sum()) // merge} image tokens but the "
                              f"contexts hold {n_placeholders} placeholders")
        inputs["pixel_values"], inputs["image_grid_thw"] = pv, grid
        inputs["mm_token_type_ids"] = (input_ids == image_token_id).long()
    elif n_placeholders:
        raise PolicyError(f"the contexts hold {n_placeholders} image placeholders but no images were given")
    device = next(model.parameters()).device
    inputs = {k: v.to(device) for k, v in inputs.items()}
    if generation_config is None:
        generation_config = GenerationConfig(
            do_sample=do_sample, temperature=temperature if do_sample else None,
            top_p=top_p if do_sample else None, top_k=top_k if do_sample else None,  # 0 = off (not the default 50)
            pad_token_id=pad_id, eos_token_id=sorted(end_ids), suppress_tokens=[image_token_id],
        )
    with torch.no_grad():
        out = model.generate(**inputs, generation_config=generation_config, max_new_tokens=max_new_tokens,
                             output_scores=True, return_dict_in_generate=True, disable_compile=True)
    new = out.sequences[:, width:]
    logps = torch.stack([torch.log_softmax(s.float(), dim=-1) for s in out.scores], dim=1) if out.scores else None
    results = []
    for i in range(len(contexts)):
        ids, lps, finished = [], [], False
        for j, t in enumerate(new[i].tolist()):
            ids.append(t)
            lps.append(float(logps[i, j, t]))
            if t in end_ids:
                finished = True
                break
        results.append(Generation(ids, lps, tok.decode(ids, skip_special_tokens=True), finished))
    return results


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

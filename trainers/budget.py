"""Context budget of a run's worst-case episode: tokens and images per turn, checked against the run's limits.

:func:`episode_budget` builds the longest conversation an env config allows with the env's own conversation
builder (``gizmo_gym.conversation``: the same system prompt, turn texts and image captions the env writes) and
counts it the way the trainers do: the chat template of :mod:`trainers.chat` per message, text tokens with the
model's tokenizer, and each image as the Qwen-VL processor expands it (``smart_resize`` to a multiple of
``patch * merge``, then one token per ``merge x merge`` patches). Worst case per turn: every ``max_turns`` turn is
taken; turn 1 shows the default view (main pairs, aux views, orthographic views), every later turn the larger of
the default view and the ``permute_axis`` view (main pairs + six asset views), which repeated ``switch_obs``
actions reach; with ``invalid_action: reject`` a later turn may also carry a rejection line. Each assistant turn
counts ``max_new_tokens_per_turn`` tokens.

Where the model's files are on this machine (``tiny:DIR``, a local checkpoint, a hub id in the local cache) the
tokenizer and image processor are read from them and every number is exact. A hub id whose files are not here is
matched by name (family and size) to :data:`FAMILY_TABLE` (values copied from the checkpoints'
``config.json`` / ``preprocessor_config.json``, cited there): image tokens stay exact, text tokens are an
estimate (:func:`estimate_text_tokens`) and are labelled so. Nothing is downloaded.

Two sequence lengths are reported: the whole conversation as the chat template renders it (what SFT trains on,
checked against ``max_length`` and the model context) and the GRPO rollout (:mod:`trainers.rollouts`: the first
prompt, then every sampled turn and env turn, without the last turn's closing ``<|im_end|>\\n``), whose part after
the first prompt is checked against ``max_completion_length``.

:func:`check_run` is called at the start of ``trainers.sft.train`` and ``trainers.grpo.train``;
:func:`plan_text` is ``--plan`` of both CLIs (``trainers.common.run_cli``). Neither loads model weights.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gizmo_gym.config import ConfigError
from gizmo_gym.conversation import SYSTEM_PROMPT, build_conversation, instruction_text
from gizmo_gym.env_config import EnvConfig
from trainers.chat import CHAT_TEMPLATE, END_OF_TURN

__all__ = ["ACTIVATION_VALUES_PER_LAYER_TOKEN", "DEFAULT_ASSISTANT_TOKENS", "FAMILY_TABLE", "EpisodeBudget",
           "ImageSettings", "ModelFacts", "RunLimits", "STAND_IN_TARGET", "TurnBudget", "activation_estimate",
           "check_budget", "check_run", "episode_budget", "estimate_text_tokens", "model_facts", "plan_text",
           "run_limits", "turn_captions", "worst_case_conversation"]

DEFAULT_ASSISTANT_TOKENS = 160
"""Tokens counted per assistant turn where a run has no per-turn cap (SFT): the default of GRPO's
``max_new_tokens_per_turn`` (an expert action is well under it)."""

STAND_IN_TARGET = ("tomato soup can", "the rightmost of the 3 tomato soup cans on the textured surface (in the main view)")
"""``(category, referring_text)`` of the worst-case turn text: the generated tasks' longest referring form
(``gizmo_gym.tasks.generate``) with a long YCB name. The target line is the one task-dependent part of a turn's
text; the 2D box is written with every coordinate as wide as ``image_size``."""

ACTIVATION_VALUES_PER_LAYER_TOKEN = 17
"""Activation values a transformer layer keeps per token and hidden unit for the backward pass: 34·h bytes in
16-bit precision (Korthikanti et al. 2022, "Reducing Activation Recomputation in Large Transformer Models",
Sec. 4.1, without the attention-score term that flash / SDPA kernels do not store). A GPT-style layer; an
estimate for Qwen's SwiGLU layers."""


# ------------------------------------------------------------------------------------------------ model facts
@dataclass(frozen=True)
class ImageSettings:
    """How a Qwen-VL image processor turns an image into LM tokens.

    Example (Qwen2.5-VL's settings: a 448 px image is 32 x 32 patches of 14 px, merged 2 x 2):
        >>> ImageSettings(patch_size=14, merge_size=2, min_pixels=3136, max_pixels=12845056).tokens(448, 448)
        256
    """

    patch_size: int
    merge_size: int
    min_pixels: int
    max_pixels: int

    def resized(self, height: int, width: int) -> tuple[int, int]:
        """The processor's resize: sides multiples of ``patch * merge``, area within ``[min_pixels, max_pixels]``,
        aspect kept (the ``smart_resize`` rule of transformers' Qwen2-VL image processor)."""
        f = self.patch_size * self.merge_size
        h, w = round(height / f) * f, round(width / f) * f
        if h * w > self.max_pixels:
            beta = math.sqrt(height * width / self.max_pixels)
            h, w = max(f, math.floor(height / beta / f) * f), max(f, math.floor(width / beta / f) * f)
        elif h * w < self.min_pixels:
            beta = math.sqrt(self.min_pixels / (height * width))
            h, w = math.ceil(height * beta / f) * f, math.ceil(width * beta / f) * f
        return h, w

    def tokens(self, height: int, width: int) -> int:
        """LM tokens of one ``height x width`` image (``<|image_pad|>`` copies; one frame)."""
        h, w = self.resized(height, width)
        return (h // self.patch_size) * (w // self.patch_size) // (self.merge_size ** 2)


@dataclass(frozen=True)
class ModelFacts:
    """What the budget needs to know about a model; ``tokenizer`` is None where text tokens are estimated."""

    name: str
    source: str
    """Where the numbers come from (the files read, or the table row)."""
    image: ImageSettings
    context_length: int | None
    """``max_position_embeddings`` of the text model (None: unknown)."""
    layers: int | None = None
    hidden: int | None = None
    vocab: int | None = None
    vision_depth: int | None = None
    vision_hidden: int | None = None
    tokenizer: object | None = None


# Copied from the checkpoints' own files on the Hugging Face hub (no download here):
# - image settings: preprocessor_config.json. Qwen2-VL-*/Qwen2.5-VL-*: "min_pixels": 3136, "max_pixels": 12845056,
#   "patch_size": 14, "merge_size": 2 (e.g. Qwen/Qwen2-VL-2B and the Qwen2.5-VL-3B-Instruct copies); the class
#   default of transformers' Qwen2VLImageProcessor is min 56*56 = 3136, max 28*28*1280 = 1003520 — the same tokens
#   for every image up to 1003520 pixels. Qwen3-VL-*: "size": {"shortest_edge": 65536, "longest_edge": 16777216},
#   "patch_size": 16, "merge_size": 2.
# - sizes: config.json (Qwen3-VL: its text_config / vision_config): max_position_embeddings, num_hidden_layers,
#   hidden_size, vocab_size; vision depth and hidden size. Qwen2-VL 32768, Qwen2.5-VL 128000, Qwen3-VL 262144.
_QWEN2_IMAGES = ImageSettings(patch_size=14, merge_size=2, min_pixels=3136, max_pixels=12845056)
_QWEN3_IMAGES = ImageSettings(patch_size=16, merge_size=2, min_pixels=65536, max_pixels=16777216)
FAMILY_TABLE = {
    # (family, size): (image settings, context, layers, hidden, vocab, vision depth, vision hidden)
    ("Qwen2-VL", "2B"): (_QWEN2_IMAGES, 32768, 28, 1536, 151936, 32, 1280),
    ("Qwen2-VL", "7B"): (_QWEN2_IMAGES, 32768, 28, 3584, 152064, 32, 1280),
    ("Qwen2.5-VL", "3B"): (_QWEN2_IMAGES, 128000, 36, 2048, 151936, 32, 1280),
    ("Qwen2.5-VL", "7B"): (_QWEN2_IMAGES, 128000, 28, 3584, 152064, 32, 1280),
    ("Qwen3-VL", "4B"): (_QWEN3_IMAGES, 262144, 36, 2560, 151936, 24, 1024),
    ("Qwen3-VL", "8B"): (_QWEN3_IMAGES, 262144, 36, 4096, 151936, 27, 1152),
}
"""Model-family settings for hub ids whose files are not on this machine (sources in the comment above)."""

_FAMILY_KEYS = {"qwen2vl": "Qwen2-VL", "qwen25vl": "Qwen2.5-VL", "qwen3vl": "Qwen3-VL"}


def _table_facts(model: str) -> ModelFacts | None:
    """The :data:`FAMILY_TABLE` row a model name matches (``Qwen/Qwen2.5-VL-3B-Instruct``, ``runs/sft_qwen2_5_vl_3b``)."""
    key = re.sub(r"[^a-z0-9]", "", model.lower())
    for token, family in _FAMILY_KEYS.items():
        m = re.search(token + r"(\d+)b", key)
        if m and (family, f"{m.group(1)}B") in FAMILY_TABLE:
            image, ctx, layers, hidden, vocab, vdepth, vhidden = FAMILY_TABLE[(family, f"{m.group(1)}B")]
            return ModelFacts(name=model, source=f"family table: {family} {m.group(1)}B (no model files here; "
                              "text tokens estimated)", image=image, context_length=ctx, layers=layers, hidden=hidden,
                              vocab=vocab, vision_depth=vdepth, vision_hidden=vhidden)
    return None


def _image_settings(image_processor) -> ImageSettings:
    size = image_processor.size
    get = size.get if isinstance(size, dict) else (lambda k: getattr(size, k, None))
    lo = get("shortest_edge") or getattr(image_processor, "min_pixels", None)
    hi = get("longest_edge") or getattr(image_processor, "max_pixels", None)
    return ImageSettings(patch_size=int(image_processor.patch_size), merge_size=int(image_processor.merge_size),
                         min_pixels=int(lo), max_pixels=int(hi))


def _config_facts(config) -> dict:
    text = config.get_text_config()
    vision = getattr(config, "vision_config", None)
    return {"context_length": getattr(text, "max_position_embeddings", None), "layers": text.num_hidden_layers,
            "hidden": text.hidden_size, "vocab": text.vocab_size,
            "vision_depth": getattr(vision, "depth", None), "vision_hidden": getattr(vision, "hidden_size", None)}


def model_facts(model: str, processor=None) -> ModelFacts | None:
    """The facts of ``model`` (hub id, local directory or ``tiny:DIR``), from the fewest sources that have them.

    Order: ``processor`` (its tokenizer and image processor) with the model's ``config.json`` where readable; the
    model's own files (a local directory, ``tiny:DIR`` built or not — an unbuilt one is the tokenizer and processor
    :mod:`trainers.tiny` would build, made in memory —, or a hub id already in the local cache; never a download);
    else :data:`FAMILY_TABLE` by name; else None.
    """
    from trainers.models import parse_tiny

    path = model
    if parse_tiny(model) is not None:
        path, size = parse_tiny(model)
        if not (Path(path) / "config.json").is_file() and processor is None:
            from trainers import tiny

            processor = tiny.build_processor(image_size=size)  # what build_tiny_vlm(DIR) writes there
            return ModelFacts(name=model, source="tiny VLM settings (trainers.tiny; DIR not built yet)",
                              image=_image_settings(processor.image_processor),
                              context_length=tiny.TEXT_CONFIG["max_position_embeddings"],
                              layers=tiny.TEXT_CONFIG["num_hidden_layers"], hidden=tiny.TEXT_CONFIG["hidden_size"],
                              vocab=len(processor.tokenizer), vision_depth=tiny.VISION_CONFIG["depth"],
                              vision_hidden=tiny.VISION_CONFIG["hidden_size"], tokenizer=processor.tokenizer)
    from transformers import AutoConfig, AutoImageProcessor, AutoTokenizer

    try:
        config = _config_facts(AutoConfig.from_pretrained(path, local_files_only=True))
    except (OSError, ValueError, KeyError):
        config = None
    if processor is not None:
        return ModelFacts(name=model, source="the given processor" + (f" and {path}/config.json" if config else ""),
                          image=_image_settings(processor.image_processor), tokenizer=processor.tokenizer,
                          **(config or {"context_length": None}))
    try:
        tok = AutoTokenizer.from_pretrained(path, local_files_only=True)
        image = _image_settings(AutoImageProcessor.from_pretrained(path, local_files_only=True))
    except (OSError, ValueError, KeyError, AttributeError, TypeError):
        return _table_facts(model)
    return ModelFacts(name=model, source=f"the model's files ({path})", image=image, tokenizer=tok,
                      **(config or {"context_length": None}))


# ------------------------------------------------------------------------------------------------ conversation
def turn_captions(env: EnvConfig, mode: str = "default") -> list[str]:
    """The captions of one observation's images, in the env's order (``gizmo_gym.render`` writes them): each main
    frame's input and render, the aux renders, then the ``ortho_axes`` views (``default``) or the six asset views
    (``permute_axis``). Assumes the task has ``num_views + aux_views`` frames (the worst case)."""
    from gizmo_gym.render import PERMUTE_AXIS_VIEWS
    from gizmo_gym.render.compose import ortho_caption

    main = range(env.num_views)
    captions = [c for k in main for c in (f"main {k}: input", f"main {k}: render")]
    if mode == "permute_axis":
        return captions + [ortho_caption(a, "asset") for a in PERMUTE_AXIS_VIEWS]
    captions += [f"aux {k}: render" for k in range(env.num_views, env.num_views + env.aux_views)]
    return captions + [ortho_caption(a, "ortho") for a in (env.signed_ortho_axes() if env.ortho else ())]


def _stand_in_rejection() -> str:
    """A rejection reason as the env shows it: the grammar's reason for an empty reply."""
    from gizmo_gym.actions import ActionError, parse_action

    try:
        parse_action("")
    except ActionError as e:
        return str(e)
    raise AssertionError("the empty reply parsed")  # the grammar requires one tag


def _turn_variants(env: EnvConfig, t: int) -> list[tuple[str, str | None]]:
    """``(mode, last_error)`` the env can show on turn ``t`` (1-based)."""
    if t == 1:
        return [("default", None)]
    out = [("default", None), ("permute_axis", None)]
    if env.invalid_action == "reject":  # a rejected turn keeps its mode (permute_axis from turn 3 on)
        out += [("default", _stand_in_rejection())] + ([("permute_axis", _stand_in_rejection())] if t >= 3 else [])
    return out


def _observation(env: EnvConfig, t: int, mode: str, last_error: str | None, target) -> dict:
    from gizmo_gym.env import MAX_PROMPT_CHARS

    category, referring = target[:2]
    box = target[2] if len(target) > 2 else (int("9" * len(str(env.image_size))),) * 4
    captions = turn_captions(env, mode)
    prompt = instruction_text(category=category, referring_text=referring, box2d=box, turn=t - 1,
                              max_turns=env.max_turns, captions=captions, last_error=last_error, mode=mode)
    return {"prompt": prompt[:MAX_PROMPT_CHARS], "images": [None] * len(captions),
            "image_valid": np.ones(len(captions), np.int8)}


def worst_case_conversation(env: EnvConfig, variants: list[tuple[str, str | None]], *,
                            system_prompt: str = SYSTEM_PROMPT, max_image_turns: int | None = None,
                            target=STAND_IN_TARGET, actions: list[str] | None = None) -> dict:
    """The conversation of an episode that shows ``variants[t]`` = ``(mode, last_error)`` on turn ``t + 1``, built
    by ``gizmo_gym.conversation.build_conversation`` (``images`` holds one ``None`` per image part).

    Args:
        target: ``(category, referring_text)`` or ``(category, referring_text, box2d)`` of the turn texts.
        actions: the assistant texts (default: empty ones, counted by the caller).
    """
    obs = [_observation(env, t + 1, mode, err, target) for t, (mode, err) in enumerate(variants)]
    actions = [""] * len(obs) if actions is None else list(actions)
    return build_conversation(obs, actions, system_prompt=system_prompt, max_image_turns=max_image_turns, as_pil=False)


# ------------------------------------------------------------------------------------------------ counting
_SPECIAL = re.compile(r"<\|[a-z_]+\|>")


def estimate_text_tokens(text: str) -> int:
    """An estimate of a Qwen tokenizer's count for ``text``: each ``<|...|>`` marker 1, each digit 1 (Qwen's
    pre-tokenizer splits numbers into single digits), the other UTF-8 bytes 3.5 to a token, rounded up."""
    specials = len(_SPECIAL.findall(text))
    rest = _SPECIAL.sub("", text)
    digits = sum(ch.isdigit() for ch in rest)
    other = len(re.sub(r"\d", "", rest).encode("utf-8"))
    return specials + digits + math.ceil(other / 3.5)


class _Counter:
    """Token counts of rendered chat text: exact with a tokenizer, else :func:`estimate_text_tokens`."""

    def __init__(self, tokenizer):
        self.tokenizer = tokenizer

    def text(self, s: str) -> int:
        if self.tokenizer is None:
            return estimate_text_tokens(s)
        return len(self.tokenizer(s, add_special_tokens=False)["input_ids"])

    def message(self, msg: dict) -> int:
        """Tokens of one message as :data:`~trainers.chat.CHAT_TEMPLATE` renders it (each image part 1 token)."""
        from transformers.utils.chat_template_utils import render_jinja_template

        rendered, _ = render_jinja_template([[msg]], chat_template=CHAT_TEMPLATE)
        return self.text(rendered[0])


@dataclass(frozen=True)
class TurnBudget:
    """One row of the budget: the system prompt (``turn`` 0) or turn ``turn`` (its user and assistant messages)."""

    turn: int
    mode: str
    images: int
    image_tokens: int
    text_tokens: int
    """Chat markup and text, image markers included (not the ``<|image_pad|>`` copies)."""
    assistant_tokens: int

    @property
    def total(self) -> int:
        return self.image_tokens + self.text_tokens + self.assistant_tokens


@dataclass(frozen=True)
class EpisodeBudget:
    """The worst-case episode of an env config for a model, in tokens."""

    facts: ModelFacts
    env: EnvConfig
    rows: list[TurnBudget]
    variants: list[tuple[str, str | None]]
    """``(mode, last_error)`` shown on each turn: :func:`worst_case_conversation` rebuilds the conversation."""
    tokens_per_image: int
    header_tokens: int
    """``<|im_start|>assistant\\n``: the generation prompt that ends every prompt."""
    closing_tokens: int
    """``<|im_end|>\\n``: closes an assistant turn (absent after a rollout's last turn)."""

    @property
    def text_exact(self) -> bool:
        return self.facts.tokenizer is not None

    @property
    def total(self) -> int:
        """The whole conversation as the chat template renders it (the SFT sequence)."""
        return sum(r.total for r in self.rows)

    @property
    def rollout_total(self) -> int:
        """The GRPO rollout sequence: the conversation without the last turn's closing."""
        return self.total - self.closing_tokens

    @property
    def first_prompt(self) -> int:
        """System prompt + first observation + generation prompt (a rollout's prompt)."""
        sys, first = self.rows[0], self.rows[1]
        return sys.total + first.image_tokens + first.text_tokens - self.closing_tokens

    @property
    def completion(self) -> int:
        """Rollout tokens after the first prompt (what ``max_completion_length`` bounds)."""
        return self.rollout_total - self.first_prompt

    @property
    def turns(self) -> list[TurnBudget]:
        return self.rows[1:]

    @property
    def image_count(self) -> int:
        return sum(r.images for r in self.rows)


def _required_facts(model: str, processor=None) -> ModelFacts:
    facts = model_facts(model, processor)
    if facts is None:
        raise ConfigError(f"context budget: model {model!r} is not on this machine and matches no row of "
                          f"trainers.budget.FAMILY_TABLE ({', '.join(f'{f} {s}' for f, s in FAMILY_TABLE)})")
    return facts


def episode_budget(env_config: EnvConfig, model: str | ModelFacts, *, system_prompt: str | None = None,
                   max_new_tokens_per_turn: int = DEFAULT_ASSISTANT_TOKENS, processor=None,
                   max_image_turns: int | None = None, turns: int | None = None, target=STAND_IN_TARGET) -> EpisodeBudget:
    """Tokens and images of the worst-case episode of ``env_config`` for ``model`` (see the module docstring).

    Args:
        env_config: the env's options (``image_size``, ``num_views``, ``aux_views``, ``ortho``, ``max_turns``, ...).
        model: a model name (:func:`model_facts` resolves it) or its :class:`ModelFacts`.
        system_prompt: the conversations' system prompt (None: ``gizmo_gym.conversation.SYSTEM_PROMPT``).
        max_new_tokens_per_turn: tokens counted for each assistant turn.
        processor: a loaded processor to count with (its tokenizer and image settings).
        max_image_turns: images only in the last N user turns (``build_conversation``'s option; SFT data).
        turns: turns of the episode (default ``env_config.max_turns``).
        target: the turn texts' target (:data:`STAND_IN_TARGET`).

    Raises:
        ConfigError: the model is neither on this machine nor in :data:`FAMILY_TABLE`.
    """
    facts = model if isinstance(model, ModelFacts) else _required_facts(model, processor)
    env = env_config
    n_turns = env.max_turns if turns is None else turns
    counter = _Counter(facts.tokenizer)
    per_image = facts.image.tokens(env.image_size, env.image_size)
    header = counter.text("<|im_start|>assistant\n")
    closing = counter.text(f"{END_OF_TURN}\n")
    prompt = SYSTEM_PROMPT if system_prompt is None else system_prompt

    def user_row(msg: dict) -> tuple[int, int]:
        n_img = sum(p["type"] == "image" for p in msg["content"])
        return n_img, counter.message(msg) - n_img  # the <|image_pad|> placeholders are counted as image tokens

    # the worst variant of each turn, turn by turn (images dominate; the text breaks ties)
    chosen = []
    for t in range(1, n_turns + 1):
        scored = []
        for v in _turn_variants(env, t):
            msg = worst_case_conversation(env, [v], system_prompt=prompt, target=target)["messages"][1]
            n_img, text = user_row(msg)
            scored.append((n_img * per_image + text, v))
        chosen.append(max(scored, key=lambda s: s[0])[1])
    conv = worst_case_conversation(env, chosen, system_prompt=prompt, max_image_turns=max_image_turns, target=target)
    msgs = conv["messages"]
    rows = [TurnBudget(0, "system", 0, 0, counter.message(msgs[0]), 0)]
    for t, (mode, err) in enumerate(chosen, start=1):
        n_img, text = user_row(msgs[2 * t - 1])
        rows.append(TurnBudget(t, mode + (" + rejection" if err else ""), n_img, n_img * per_image,
                               text + header + closing, max_new_tokens_per_turn))
    return EpisodeBudget(facts=facts, env=env, rows=rows, variants=chosen, tokens_per_image=per_image, header_tokens=header,
                         closing_tokens=closing)


# ------------------------------------------------------------------------------------------------ runs
@dataclass(frozen=True)
class RunLimits:
    """What a run config says about its episodes and its token limits."""

    kind: str
    """``grpo`` (rollouts, ``max_completion_length``) or ``sft`` (whole conversations, ``max_length``)."""
    model: str
    """The model whose tokenizer and processor count (GRPO: the SFT warm start's model while ``model`` is unbuilt)."""
    env: EnvConfig
    env_source: str
    env_known: bool
    """False where the env is an assumption (EnvConfig defaults): the check then does not refuse."""
    system_prompt: str
    assistant_tokens: int
    turns: int
    max_image_turns: int | None
    limit_name: str | None
    limit: int | None
    bytes_per_value: int
    gradient_checkpointing: bool


def _sft_env(cfg) -> tuple[EnvConfig, str, bool, int | None, str]:
    """(env, where from, known, max_image_turns, history) of an SFT run's data."""
    import dataclasses

    from expert.manifest import read_manifest

    man = read_manifest(cfg.dataset) if Path(cfg.dataset).is_dir() else None
    if man is not None and isinstance(man.get("config"), dict) and isinstance(man["config"].get("env"), dict):
        data = man["config"]
        names = {f.name for f in dataclasses.fields(EnvConfig)}
        env = EnvConfig(**{k: v for k, v in data["env"].items() if k in names})
        window = data.get("max_image_turns") or data["env"].get("image_history")  # either spelling of the window
        return env, f"{cfg.dataset}/manifest.json", True, window, data.get("history", "full")
    if cfg.scripted_warmup is not None:
        return cfg.scripted_warmup.env, "scripted_warmup.env", True, None, "full"
    if getattr(cfg, "data_config", None) is not None:  # the set SFT generates first
        from expert.data_config import DataConfig
        from trainers.config import load_config

        data = load_config(cfg.data_config, DataConfig).validate()
        return data.env, f"{cfg.data_config} (data_config: the set is generated first)", True, data.env.image_history, \
            data.history
    return EnvConfig(), (f"EnvConfig defaults (an assumption: {cfg.dataset} has no expert.generate manifest "
                         "on this machine)"), False, None, "full"


def _env_prompt(env: EnvConfig) -> str:
    """The env options' own ``system_prompt`` where they set one, else ``SYSTEM_PROMPT``."""
    return env.kwargs().get("system_prompt") or SYSTEM_PROMPT


def run_limits(cfg) -> RunLimits:
    """The :class:`RunLimits` of a ``GRPORunConfig`` (it has ``max_completion_length``) or an ``SFTRunConfig``."""
    bytes_per_value = 2 if cfg.bf16 or cfg.dtype in ("bfloat16", "float16") else 4
    if hasattr(cfg, "max_completion_length"):
        model = cfg.model
        if cfg.init_sft_config and not Path(cfg.model).exists():
            import yaml

            model = yaml.safe_load(Path(cfg.init_sft_config).read_text()).get("model", cfg.model)
        return RunLimits(kind="grpo", model=model, env=cfg.env, env_source="the config's env", env_known=True,
                         system_prompt=cfg.system_prompt or _env_prompt(cfg.env),
                         assistant_tokens=cfg.max_new_tokens_per_turn,
                         turns=cfg.env.max_turns, max_image_turns=cfg.env.image_history,
                         limit_name="max_completion_length",
                         limit=cfg.max_completion_length, bytes_per_value=bytes_per_value,
                         gradient_checkpointing=cfg.gradient_checkpointing)
    env, source, known, window, history = _sft_env(cfg)
    warm = cfg.scripted_warmup
    return RunLimits(kind="sft", model=cfg.model, env=env, env_source=source, env_known=known,
                     system_prompt=(warm.system_prompt or _env_prompt(env)) if warm is not None else _env_prompt(env),
                     assistant_tokens=DEFAULT_ASSISTANT_TOKENS, turns=1 if history == "none" else env.max_turns,
                     max_image_turns=window, limit_name="max_length" if cfg.max_length is not None else None,
                     limit=cfg.max_length, bytes_per_value=bytes_per_value,
                     gradient_checkpointing=cfg.gradient_checkpointing)


def _budget_for(limits: RunLimits, facts: ModelFacts) -> EpisodeBudget:
    return episode_budget(limits.env, facts, system_prompt=limits.system_prompt,
                          max_new_tokens_per_turn=limits.assistant_tokens, max_image_turns=limits.max_image_turns,
                          turns=limits.turns)


def _problems(b: EpisodeBudget, limits: RunLimits) -> list[str]:
    """What does not fit, one clause each."""
    seq = b.rollout_total if limits.kind == "grpo" else b.total
    out = []
    if limits.limit is not None:
        used = b.completion if limits.kind == "grpo" else b.total
        if used > limits.limit:
            out.append(f"{used:,} tokens{' after the first prompt' if limits.kind == 'grpo' else ''} > "
                       f"{limits.limit_name} {limits.limit:,}")
    ctx = b.facts.context_length
    if ctx is not None and seq > ctx:
        out.append(f"the whole sequence {seq:,} > the model context {ctx:,}")
    return out


def check_budget(b: EpisodeBudget, limits: RunLimits) -> None:
    """Raise a one-line :class:`ConfigError` with the numbers when the worst-case episode exceeds a limit."""
    problems = _problems(b, limits)
    if not problems:
        return
    top = max(b.turns, key=lambda r: r.total)
    ctx, seq = b.facts.context_length, (b.rollout_total if limits.kind == "grpo" else b.total)
    if ctx is not None and seq <= ctx:
        problems.append(f"the whole sequence {seq:,} fits the model context {ctx:,}")
    raise ConfigError(
        f"context budget: the worst-case episode does not fit: {len(b.turns)} turns x up to {top.total:,} tokens a "
        f"turn ({top.images} images x {b.tokens_per_image} = {top.image_tokens:,} image + {top.text_tokens:,} text + "
        f"{top.assistant_tokens} assistant){' (text estimated)' if not b.text_exact else ''}: " + "; ".join(problems)
        + "; use fewer env.max_turns / num_views / image_size, or raise the limit "
        "(python -m trainers.sft|grpo --config C --plan shows every turn)")


def check_run(cfg, *, processor=None, env_factory=None, train_dataset=None) -> EpisodeBudget | None:
    """The budget check of ``trainers.sft.train`` / ``trainers.grpo.train``: refuse a run whose worst-case episode
    cannot fit (:func:`check_budget`); return the budget, or None where nothing is checked — a custom
    ``env_factory`` or ``train_dataset`` (the config does not describe its episodes), an SFT dataset whose env is
    unknown here, or a model neither on this machine nor in :data:`FAMILY_TABLE` (a line says so)."""
    if env_factory is not None or train_dataset is not None:
        return None
    limits = run_limits(cfg)
    if not limits.env_known:
        return None
    facts = model_facts(limits.model, processor)
    if facts is None:
        print(f"== context budget not checked: {limits.model} is not on this machine and not in "
              "trainers.budget.FAMILY_TABLE")
        return None
    b = _budget_for(limits, facts)
    check_budget(b, limits)
    return b


# ------------------------------------------------------------------------------------------------ plan
def activation_estimate(b: EpisodeBudget, seq_tokens: int, *, bytes_per_value: int, checkpointing: bool) -> dict:
    """An estimate of the activation memory (bytes) of one training sequence of ``seq_tokens`` tokens.

    Per tower with ``L`` layers of width ``h`` over ``n`` positions and ``k`` =
    :data:`ACTIVATION_VALUES_PER_LAYER_TOKEN`: ``k·L·n·h·bytes`` without gradient checkpointing, ``(L + k)·n·h·bytes``
    with it (each layer's input kept, one layer recomputed at a time). The language model runs over the sequence,
    the vision tower over every image patch (``merge²`` patches per image token; counts only when its layers are
    trained). Logits: ``n·vocab·4`` (fp32 logits of every position, an upper bound). Keys are None where a size is
    unknown.
    """
    f = b.facts

    def tower(layers, width, n):
        if layers is None or width is None:
            return None
        k = ACTIVATION_VALUES_PER_LAYER_TOKEN
        return ((layers + k) if checkpointing else k * layers) * n * width * bytes_per_value

    patches = b.image_count * b.tokens_per_image * f.image.merge_size ** 2
    return {"language_model": tower(f.layers, f.hidden, seq_tokens),
            "logits": None if f.vocab is None else seq_tokens * f.vocab * 4,
            "vision_tower": tower(f.vision_depth, f.vision_hidden, patches), "patches": patches}


def _size(n) -> str:
    if n is None:
        return "unknown"
    return f"{n / 2 ** 30:,.2f} GiB" if n >= 2 ** 30 else f"{n / 2 ** 20:,.1f} MiB"


def plan_text(cfg, processor=None) -> str:
    """The ``--plan`` report of a run config: per-turn tokens, the totals against the limits, an activation estimate."""
    limits = run_limits(cfg)
    b = _budget_for(limits, _required_facts(limits.model, processor))
    f, env = b.facts, limits.env
    grpo = limits.kind == "grpo"
    est = "" if b.text_exact else " (estimated)"
    lines = [
        f"== context budget plan ({limits.kind}): model {limits.model}",
        f"   numbers from: {f.source}",
        f"   images: patch {f.image.patch_size}, merge {f.image.merge_size}, "
        f"pixels {f.image.min_pixels:,}..{f.image.max_pixels:,}; "
        f"a {env.image_size}x{env.image_size} image -> {'x'.join(map(str, f.image.resized(env.image_size, env.image_size)))}"
        f" -> {b.tokens_per_image} tokens",
        f"   env ({limits.env_source}): {env.num_views} views, {env.aux_views} aux, ortho {env.ortho}, {env.image_size} px, "
        f"max_turns {env.max_turns}, invalid_action {env.invalid_action}; images per turn: default "
        f"{len(turn_captions(env))}, permute_axis {len(turn_captions(env, 'permute_axis'))}"
        + (f"; images in the last {limits.max_image_turns} turns only" if limits.max_image_turns else ""),
        f"   worst case: {limits.turns} turns; turn 1 default view, later turns the larger view; "
        f"{limits.assistant_tokens} tokens per assistant turn"
        + ("" if grpo else " (SFT has no cap: GRPO's default max_new_tokens_per_turn)"),
        "",
        f"   {'turn':>4}  {'mode':<26} {'images':>6} {'image':>7} {'text' + est:>{5 + len(est)}} {'assistant':>9} "
        f"{'turn total':>10} {'cumulative':>10}" + (f" {'after prompt':>12}" if grpo else ""),
    ]
    cum = 0
    for r in b.rows:
        cum += r.total
        cut = b.closing_tokens if grpo and r.turn == len(b.turns) else 0  # a rollout's last turn is not closed
        row = (f"   {r.turn:>4}  {r.mode:<26} {r.images:>6} {r.image_tokens:>7,} {r.text_tokens - cut:>{5 + len(est)},} "
               f"{r.assistant_tokens:>9,} {r.total - cut:>10,} {cum - cut:>10,}")
        if grpo:
            row += f" {'-' if r.turn == 0 else f'{cum - cut - b.first_prompt:,}':>12}"
        lines.append(row)
    seq = b.rollout_total if grpo else b.total
    lines += [
        "",
        f"   worst-case episode: {seq:,} tokens, {b.image_count} images"
        + (f"; first prompt {b.first_prompt:,}, after it {b.completion:,}" if grpo else ""),
    ]
    problems = _problems(b, limits)
    limit = (f"{limits.limit_name} {limits.limit:,}" if limits.limit is not None else
             "no max_length (no truncation)")
    ctx = f"{f.context_length:,}" if f.context_length else "unknown"
    lines.append(f"   limits: {limit}; model context {ctx} -> "
                 + ("fits" if not problems else "DOES NOT FIT: " + "; ".join(problems))
                 + ("" if limits.env_known else " (env assumed; trainers.sft.train does not check it)"))
    act = activation_estimate(b, seq, bytes_per_value=limits.bytes_per_value, checkpointing=limits.gradient_checkpointing)
    k, nb = ACTIVATION_VALUES_PER_LAYER_TOKEN, limits.bytes_per_value
    layers = f"(layers {f.layers} + {k})" if limits.gradient_checkpointing else f"{k} x layers {f.layers}"
    lines += [
        f"   activation memory of one training sequence (an ESTIMATE; {nb}-byte values, gradient "
        f"checkpointing {'on' if limits.gradient_checkpointing else 'off'}):",
        f"     language model {_size(act['language_model'])} = {layers} x seq {seq:,} x hidden {f.hidden} x {nb} B",
        f"     logits {_size(act['logits'])} = seq {seq:,} x vocab {f.vocab} x 4 B (fp32, every position: an upper bound)",
        f"     vision tower {_size(act['vision_tower'])} over {act['patches']:,} patches, depth {f.vision_depth}, hidden "
        f"{f.vision_hidden} (same formula; only when its layers are trained)",
        f"     factor {k}: activation values per layer, token and hidden unit (Korthikanti et al. 2022, 34·h bytes "
        "in 16-bit without the attention scores)",
        "   exact: images per turn, image tokens, assistant tokens (the cap); "
        + ("text tokens (the model's tokenizer)" if b.text_exact else
           "estimated: text tokens (no tokenizer here: <|..|> markers and digits 1 each, other bytes / 3.5)")
        + "; the target line is a stand-in (trainers.budget.STAND_IN_TARGET)",
    ]
    return "\n".join(lines)

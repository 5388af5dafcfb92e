"""The chat template every trainer and the VLM policy render conversations with.

It is the Qwen-VL ("ChatML") layout — ``<|im_start|>role\\n ... <|im_end|>`` with each image as
``<|vision_start|><|image_pad|><|vision_end|>`` — plus a ``{% generation %}`` block around the assistant
turns that carry a loss. An assistant message flagged ``"train": false`` (an injected DART error, paper
Eq. 8 ``w_t = 0``) is rendered *outside* the block, so TRL's ``assistant_only_loss`` gives it no loss while
it stays in the context. Assistant messages without the flag (or with ``None``, as Arrow fills missing fields)
are trained.

The layout follows Qwen2.5-VL's own template (minus its default system prompt; the env's conversations
always carry one), so it can be installed on a pretrained Qwen-VL processor (:func:`install_chat_template`).
Newlines are emitted as ``{{ '\\n' }}`` expressions so that whitespace control never eats them. Imports nothing
from ``gizmo_gym``.
"""

from __future__ import annotations

CHAT_TEMPLATE = (
    "{%- for message in messages -%}"
    "{%- if message['content'] is string -%}"
    "{%- set parts = [{'type': 'text', 'text': message['content']}] -%}"
    "{%- else -%}"
    "{%- set parts = message['content'] -%}"
    "{%- endif -%}"
    "<|im_start|>{{ message['role'] }}{{ '\\n' }}"
    "{%- if message['role'] == 'assistant' -%}"
    "{%- if message.get('train') is not false -%}"
    "{% generation %}"
    "{%- for part in parts -%}{%- if part['type'] == 'text' -%}{{ part['text'] }}{%- endif -%}{%- endfor -%}"
    "<|im_end|>"
    "{% endgeneration %}"
    "{%- else -%}"
    "{%- for part in parts -%}{%- if part['type'] == 'text' -%}{{ part['text'] }}{%- endif -%}{%- endfor -%}"
    "<|im_end|>"
    "{%- endif -%}"
    "{{ '\\n' }}"
    "{%- else -%}"
    "{%- for part in parts -%}"
    "{%- if part['type'] == 'image' -%}<|vision_start|><|image_pad|><|vision_end|>"
    "{%- elif part['type'] == 'text' -%}{{ part['text'] }}"
    "{%- endif -%}"
    "{%- endfor -%}"
    "<|im_end|>{{ '\\n' }}"
    "{%- endif -%}"
    "{%- endfor -%}"
    "{%- if add_generation_prompt -%}<|im_start|>assistant{{ '\\n' }}{%- endif -%}"
)
"""Jinja chat template (ChatML + Qwen-VL image markers + per-turn ``train`` masking)."""

END_OF_TURN = "<|im_end|>"
"""The token that closes every turn (:data:`CHAT_TEMPLATE` writes it after each message): generation stops on
it (:func:`trainers.generation.generate_turns`), a GRPO turn cut by the token cap is closed with it
(:mod:`trainers.rollouts`), and the tiny tokenizer uses it as EOS (:mod:`trainers.tiny`)."""


def install_chat_template(processor) -> None:
    """Set :data:`CHAT_TEMPLATE` on a processor and on its tokenizer (in place).

    Args:
        processor: a transformers processor (with ``.tokenizer``) or a bare tokenizer.
    """
    processor.chat_template = CHAT_TEMPLATE
    tokenizer = getattr(processor, "tokenizer", None)
    if tokenizer is not None:
        tokenizer.chat_template = CHAT_TEMPLATE

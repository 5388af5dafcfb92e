"""Small generated conversation sets in the env's chat format, for trainer tests (no env needed).

Each conversation: a system prompt, 2-4 user turns with one or two 112 px images each, and an assistant
action per turn written by ``gizmo_gym.actions.format_action``. The background colour of the first image
decides the sign of the rotation in ``update_pose`` turns (a whole-image cue a tiny random-init vision tower
can pick up); some assistant turns are flagged ``"train": false`` like injected DART errors.
"""

from __future__ import annotations

import random

from datasets import Dataset, Features, Image, List, Value
from PIL import Image as PILImage

from gizmo_gym.actions import Stop, UpdatePose, format_action

SYSTEM_PROMPT = "You are a placement agent. Reply with exactly one action tag."
COLOURS = {"warm": (200, 60, 40), "cold": (40, 80, 200)}

FEATURES = Features({
    "messages": List({
        "role": Value("string"),
        "content": List({"type": Value("string"), "text": Value("string")}),
        "train": Value("bool"),
    }),
    "images": List(Image()),
    "cue": Value("string"),
})


def _image(colour: tuple[int, int, int], rng: random.Random, size: int = 112) -> PILImage.Image:
    img = PILImage.new("RGB", (size, size), colour)
    x, y = rng.randrange(size - 20), rng.randrange(size - 20)
    img.paste((230, 230, 60), (x, y, x + 16, y + 16))  # a distractor the label does not depend on
    return img


def action_for(cue: str, rng: random.Random, last: bool) -> str:
    """The fixture's ground-truth action: ``stop`` on the last turn, else a rotation signed by the cue."""
    if last:
        return format_action(Stop())
    angle = rng.choice([5.0, 10.0, 15.0, 20.0]) * (1 if cue == "warm" else -1)
    return format_action(UpdatePose(rotate={"z": angle}))


def conversation(seed: int, image_size: int = 112, inject: bool = True) -> dict:
    """One conversation row (``messages``, ``images``, ``cue``)."""
    rng = random.Random(seed)
    cue = rng.choice(sorted(COLOURS))
    n_turns = rng.randint(2, 4)
    messages = [{"role": "system", "content": [{"type": "text", "text": SYSTEM_PROMPT}], "train": None}]
    images = []
    for t in range(n_turns):
        n_img = 2 if t == 0 else 1
        parts = [{"type": "text", "text": f"Turn {t + 1}, {n_turns - t} turns left."}]
        for _ in range(n_img):
            parts.append({"type": "image", "text": None})
            images.append(_image(COLOURS[cue], rng, image_size))
        messages.append({"role": "user", "content": parts, "train": None})
        last = t == n_turns - 1
        injected = inject and not last and t > 0 and rng.random() < 0.3
        text = format_action(UpdatePose(translate={"x": 0.5})) if injected else action_for(cue, rng, last)
        messages.append({"role": "assistant", "content": [{"type": "text", "text": text}], "train": not injected})
    return {"messages": messages, "images": images, "cue": cue}


def conversation_dataset(n: int, seed: int = 0, image_size: int = 112, inject: bool = True) -> Dataset:
    """``n`` conversations as a ``datasets.Dataset`` with TRL's vision-conversation columns."""
    rows = [conversation(seed * 100003 + i, image_size, inject) for i in range(n)]
    return Dataset.from_list(rows, features=FEATURES)


def first_turn_prompts(ds: Dataset) -> list[tuple[list[dict], list]]:
    """(messages up to the first user turn, its images) of each row: the prompts to measure parse rates on."""
    out = []
    for row in ds:
        msgs = row["messages"][:2]
        n_img = sum(p["type"] == "image" for p in msgs[1]["content"])
        out.append((msgs, row["images"][:n_img]))
    return out

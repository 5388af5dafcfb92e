"""The prompt keeps its instructions whatever the model wrote, and its 2D box is in the pixels of the image shown."""

import dataclasses
import re

import gymnasium as gym
import numpy as np
import pytest

import gizmo_gym  # noqa: F401  (registers the env)
from gizmo_gym.actions import MAX_ACTION_CHARS, MAX_QUOTE_CHARS
from gizmo_gym.env import MAX_PROMPT_CHARS

S = 48
LONG = "k" * 2000
BOGUS = [  # each well under the 2,048-character action limit, each quoting model text in its reason
    '<update_pose>{"%s":{"z":1}}</update_pose>' % LONG,                     # unknown key in update_pose
    '<update_pose>{"rotate":{"%s":1}}</update_pose>' % LONG,                # unknown key in rotate
    '<update_pose>{"%s":1,"%s":2}</update_pose>' % (LONG[:1000], LONG[:1000]),  # duplicate key
    '<stop>{"%s":1}</stop>' % LONG,                                         # stop with keys
    '<permute_axis>{"x":"y","z":"x","%s":1}</permute_axis>' % LONG[:1990],  # unknown key in permute_axis
    "<%s>{}</%s>" % (LONG[:1000], LONG[:1000]),                             # unknown action name
    "<switch_obs>%s</switch_obs>" % ("\u00e9" * 2000),                      # unknown mode, non-ASCII
    '<update_pose>{"%s":1}</update_pose>' % ("\U0001f600" * 1000),          # non-ASCII key: 10 chars escaped
]


@pytest.mark.parametrize("action", BOGUS)
def test_a_long_rejected_action_keeps_the_instructions_in_the_prompt(tasks, action):
    assert len(action) <= MAX_ACTION_CHARS  # parsed, not refused for its length
    env = gym.make("GizmoPlacement-v0", tasks=tasks, image_size=S, invalid_action="reject")
    obs0, _ = env.reset(seed=0, options={"task": 0})
    obs, r, term, trunc, info = env.step(action)
    env.close()
    reason = info["action"]["reason"]
    assert not info["action"]["valid"] and reason.isascii()
    assert len(reason) <= 100 + MAX_QUOTE_CHARS, reason  # the fixed text of the longest message + the quote
    prompt = obs["prompt"]
    assert f"Your last action was rejected: {reason}\n" in prompt and len(prompt) < MAX_PROMPT_CHARS
    assert prompt.endswith("\nReply with one action tag.")
    assert all(f"{i + 1}. {c}" in prompt for i, c in enumerate(info["captions"])) and len(info["captions"]) == 5
    # the same prompt as before the action, plus the one reason line (the turn counter moved on)
    before = obs0["prompt"].replace("Turn 1 of 12 (12 left)", "Turn 2 of 12 (11 left)").splitlines()
    assert prompt.splitlines() == before[:2] + [f"Your last action was rejected: {reason}"] + before[2:]


def _shown_box(prompt: str) -> list[int]:
    m = re.search(r"its 2D box in the first input image: \[(\d+), (\d+), (\d+), (\d+)\]", prompt)
    return [int(v) for v in m.groups()]


def _shown_input(task, rgb, size):
    """The prompt's box and the first input image after ``reset`` on ``task`` with frame 0's RGB replaced."""
    f0 = task.frames[0]
    painted = dataclasses.replace(task, frames=[dataclasses.replace(f0, rgb=rgb)] + list(task.frames[1:]))
    env = gym.make("GizmoPlacement-v0", tasks=[painted], image_size=size, ortho=False)
    obs, info = env.reset(seed=0)
    env.close()
    assert info["captions"][0] == "main 0: input"
    return _shown_box(obs["prompt"]), obs["images"][0].astype(int)


@pytest.mark.parametrize("size", [64, 100])
def test_the_prompts_2d_box_is_in_the_pixels_of_the_shown_input_image(tasks, size):
    """Paint the target in a colour the capture lacks; find it in the letterboxed image the policy sees."""
    task = tasks[0]
    f0 = task.frames[0]
    assert f0.rgb.shape[:2] == (240, 320)  # scaled by size / 320 into the square, black bars above and below
    # a saturated colour far (> 128 in some channel) from every pixel of the capture: only painted pixels have it
    far = [c for c in ([255, 0, 255], [0, 255, 0], [0, 255, 255], [0, 0, 255], [255, 0, 0], [255, 255, 0])
           if (np.abs(f0.rgb.astype(int) - c).max(axis=2) > 128).all()]
    paint = np.array(far[0])
    # the capture's box painted solid: the stated box is its scaled copy, to the pixel (edges blend)
    x1, y1, x2, y2 = (int(v) for v in f0.box2d)
    rgb = f0.rgb.copy()
    rgb[y1:y2, x1:x2] = paint
    box, shown = _shown_input(task, rgb, size)
    ys, xs = np.nonzero(np.abs(shown - paint).max(axis=2) < 128)  # pixels more than half covered
    found = [xs.min(), ys.min(), xs.max() + 1, ys.max() + 1]
    assert all(abs(a - b) <= 1 for a, b in zip(box, found)) and all(0 <= v <= size for v in box), (box, found)
    # the object's mask painted: every clearly painted pixel of the shown image lies inside the stated box
    rgb = f0.rgb.copy()
    rgb[f0.mask] = paint
    box2, shown = _shown_input(task, rgb, size)
    ys, xs = np.nonzero(np.abs(shown - paint).max(axis=2) < 128)
    assert box2 == box and len(xs) > 50
    assert box[0] <= xs.min() and xs.max() < box[2] and box[1] <= ys.min() and ys.max() < box[3]

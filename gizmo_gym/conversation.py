"""Text of the observation and the chat-conversation builder: the one place where an episode becomes a
VLM conversation.

``instruction_text`` writes the user text of one turn (task, target cue, turn counter, the images'
captions, the last action's rejection reason). ``build_conversation`` turns (observation history,
action history) into TRL's vision-conversation format::

    {"messages": [{"role": "system", "content": [{"type": "text", "text": SYSTEM_PROMPT}]},
                  {"role": "user", "content": [{"type": "text", ...}, {"type": "image"}, ...]},
                  {"role": "assistant", "content": [{"type": "text", "text": "<stop>{}</stop>"}], "train": True},
                  ...],
     "images": [PIL.Image, ...]}     # fills the {"type": "image"} parts in order

It is used by the expert's data writer, every trainer and every VLM policy. Imports no renderer.
"""

from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np

from gizmo_gym import pose as _pose

__all__ = ["SYSTEM_PROMPT", "instruction_text", "observation_images", "build_conversation", "user_content",
           "image_data_url", "openai_messages"]

SYSTEM_PROMPT = f"""You align a 3D asset to a real RGB-D capture by operating a 3D editor's gizmo.
Each turn you see the capture and renders of the scene point cloud with the asset at its current pose,
its yellow 3D box and the gizmo: red = local x, green = local y, blue = local z. Green shading on the
asset marks parts hidden behind the point cloud. Reply with exactly one action tag and nothing else:
<update_pose>{{"rotate":{{"z":Z,"x":X,"y":Y,"order":"ZXY"}},"translate":{{"x":X,"y":Y,"z":Z}},"scale":{{"x":X,"y":Y,"z":Z}}}}</update_pose>
  edits in the asset's local frame, rotation first (degrees, ZXY order); translate and scale are
  fractions of the current size (scale 0.1 = 10% larger). Give any non-empty subset of the fields.
  Bounds: |rotate| <= {_pose.ROTATE_BOUND_DEG:g}, |translate| <= {_pose.TRANSLATE_BOUND:g}, {_pose.SCALE_DELTA_MIN:g} <= scale <= {_pose.SCALE_DELTA_MAX:g}.
<switch_obs>permute_axis</switch_obs>
  next turn shows the asset alone along its six signed local axes (the state does not change).
<permute_axis>{{"x":"-y","z":"x"}}</permute_axis>
  re-maps the local axes: the new x and z are the given signed old axes (x, -x, y, -y, z, -z;
  perpendicular), y follows by the right-hand rule.
<stop>{{}}</stop>
  ends the episode when the asset is aligned."""


def instruction_text(
    *,
    category: str,
    referring_text: str,
    box2d: Sequence[float] | None,
    turn: int,
    max_turns: int,
    captions: Sequence[str],
    last_error: str | None = None,
    mode: str = "default",
) -> str:
    """The user text of one turn. ``turn`` counts the turns already taken (0 on the first observation);
    ``box2d`` is the target's ``[x1, y1, x2, y2]`` in the pixels of the first input image as the policy sees
    it (the env converts the capture's box to the resized, letterboxed image)."""
    lines = [f"Turn {turn + 1} of {max_turns} ({max_turns - turn} left)."]
    target = f"Target: {category}" + (f" - {referring_text}" if referring_text else "")
    if box2d is not None:
        x1, y1, x2, y2 = (int(round(float(v))) for v in box2d)
        target += f"; its 2D box in the first input image: [{x1}, {y1}, {x2}, {y2}] (pixels x1, y1, x2, y2)"
    lines.append(target + ".")
    if last_error:
        lines.append(f"Your last action was rejected: {last_error}")
    if mode == "permute_axis":
        lines.append("View mode: permute_axis (the asset alone along its signed local axes).")
    lines.append("Images: " + "; ".join(f"{i + 1}. {c}" for i, c in enumerate(captions)) + ".")
    lines.append("Reply with one action tag.")
    return "\n".join(lines)


def observation_images(obs: Mapping) -> list[np.ndarray]:
    """The valid images (uint8 HWC) of an env observation, in order."""
    valid = np.asarray(obs["image_valid"]).astype(bool)
    return [obs["images"][i] for i in np.flatnonzero(valid)]


def user_content(text: str, n_images: int) -> list[dict]:
    """A user message's content: the turn text, then one ``{"type": "image"}`` part per image."""
    return [{"type": "text", "text": text}] + [{"type": "image"} for _ in range(n_images)]


def build_conversation(
    observations: Sequence[Mapping],
    actions: Sequence[str],
    *,
    train: Sequence[bool] | None = None,
    system_prompt: str = SYSTEM_PROMPT,
    max_image_turns: int | None = None,
    as_pil: bool = True,
) -> dict:
    """Chat ``messages`` + ``images`` from an episode's observations and the actions taken after each.

    Args:
        observations: env observations (dicts with ``prompt``, ``images``, ``image_valid``), one per turn.
        actions: the assistant's action texts; ``len(actions)`` is ``len(observations)`` (a finished
            episode) or one less (a conversation awaiting the next action).
        train: per-assistant-turn loss flags (default all True); injected error turns get False.
        max_image_turns: keep images only for the last N user turns (older turns keep their text and say
            the images were omitted) to bound the context length; None keeps all.
        as_pil: convert images to ``PIL.Image`` (TRL's format) or keep numpy arrays.
    """
    if len(actions) not in (len(observations), len(observations) - 1):
        raise ValueError(f"{len(observations)} observations need {len(observations)} or {len(observations) - 1} actions, got {len(actions)}")
    flags = [True] * len(actions) if train is None else [bool(t) for t in train]
    if len(flags) != len(actions):
        raise ValueError(f"train has {len(flags)} flags for {len(actions)} actions")
    messages: list[dict] = [{"role": "system", "content": [{"type": "text", "text": system_prompt}]}]
    images: list = []
    first_kept = 0 if max_image_turns is None else max(0, len(observations) - max_image_turns)
    for t, obs in enumerate(observations):
        imgs = observation_images(obs) if t >= first_kept else []
        text = str(obs["prompt"]) if imgs or t >= first_kept else str(obs["prompt"]) + "\n(images of this turn omitted)"
        messages.append({"role": "user", "content": user_content(text, len(imgs))})
        images.extend(imgs)
        if t < len(actions):
            messages.append({"role": "assistant", "content": [{"type": "text", "text": actions[t]}], "train": flags[t]})
    if as_pil:
        from PIL import Image

        images = [Image.fromarray(np.asarray(im)) for im in images]
    return {"messages": messages, "images": images}


def image_data_url(image) -> str:
    """An image (``PIL.Image`` or uint8 ``(H, W, 3)`` array) as a ``data:image/png;base64,...`` URL."""
    import base64
    import io

    from PIL import Image

    if not isinstance(image, Image.Image):
        image = Image.fromarray(np.asarray(image, dtype=np.uint8))
    buf = io.BytesIO()
    image.save(buf, format="PNG")
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def openai_messages(messages: Sequence[Mapping], images: Sequence, *, encode=image_data_url,
                    text_as_string: bool = True) -> list[dict]:
    """Messages of :func:`build_conversation` as OpenAI chat-completions messages (the format of served VLMs
    and of SkyRL's multimodal envs).

    A user turn becomes its parts in order: ``{"type": "text"}`` stays, each ``{"type": "image"}`` becomes
    ``{"type": "image_url", "image_url": {"url": encode(next image)}}``. System and assistant turns become plain
    text (``text_as_string``) or keep their text parts. Other keys (the ``train`` flag) are dropped.

    Raises:
        ValueError: the image parts and ``images`` differ in number, a non-user turn holds an image, or a part
            type is unknown.
    """
    out, it, used = [], iter(images), 0
    for m in messages:
        role, content = m["role"], m["content"]
        if isinstance(content, str):
            out.append({"role": role, "content": content})
            continue
        if role != "user":
            bad = sorted({str(p.get("type")) for p in content} - {"text"})
            if bad:
                raise ValueError(f"a {role} message may hold text parts only, got {bad}")
            text = "".join(p.get("text", "") for p in content)
            out.append({"role": role, "content": text if text_as_string else
                        [{"type": "text", "text": p["text"]} for p in content]})
            continue
        parts = []
        for p in content:
            if p.get("type") == "text":
                parts.append({"type": "text", "text": p["text"]})
            elif p.get("type") == "image":
                try:
                    im = next(it)
                except StopIteration:
                    raise ValueError(f"the messages have more image parts than the {len(images)} images") from None
                used += 1
                parts.append({"type": "image_url", "image_url": {"url": encode(im)}})
            else:
                raise ValueError(f"unknown content part type {p.get('type')!r}")
        out.append({"role": "user", "content": parts})
    if used != len(images):
        raise ValueError(f"{len(images)} images for {used} image parts")
    return out

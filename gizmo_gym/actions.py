"""The GizmoAct action grammar: the only parser and formatter of action text in the project.

One action per turn, written as exactly one XML-style tag, optionally surrounded by whitespace::

    <update_pose>{"rotate":{"z":8.25,"x":-2.50,"y":3.10,"order":"ZXY"},
                  "translate":{"x":0.10,"y":-0.04,"z":0.02},
                  "scale":{"x":0.05,"y":-0.03,"z":0.02}}</update_pose>
    <permute_axis>{"x":"-y","z":"x"}</permute_axis>
    <switch_obs>permute_axis</switch_obs>
    <stop>{}</stop>

``parse_action`` returns a typed action or raises ``ActionError`` whose message is a short reason a
model can read and act on. It never raises anything else, for any input string. Numeric bounds come
from ``gizmo_gym.pose`` (the pose update owns them). The env, the expert's writer, every trainer and
every policy call this module; nothing else parses actions.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass
from typing import Mapping, Union

from gizmo_gym import pose as _pose
from gizmo_gym.errors import ActionError, PoseError

__all__ = [
    "ActionError",
    "UpdatePose",
    "PermuteAxis",
    "SwitchObs",
    "Stop",
    "Action",
    "ACTION_NAMES",
    "SWITCH_OBS_MODES",
    "MAX_ACTION_CHARS",
    "MAX_QUOTE_CHARS",
    "DECIMALS",
    "PRECISION",
    "parse_action",
    "format_action",
    "action_to_dict",
    "apply_action",
]

ACTION_NAMES = ("update_pose", "permute_axis", "switch_obs", "stop")
#: Rendering modes ``switch_obs`` may request. ``permute_axis`` = the six signed-axis asset views.
SWITCH_OBS_MODES = ("permute_axis",)
#: Longer texts are rejected before any parsing (a runaway generation is not an action).
MAX_ACTION_CHARS = 2048
#: Model text quoted in a rejection message (a key, a tag name, a value) is cut to this many characters,
#: so a long bogus key cannot crowd the instructions out of the next prompt.
MAX_QUOTE_CHARS = 40
#: ``format_action`` writes numbers with this many decimals (the editor interface's precision) ...
DECIMALS = 2
#: ... so a delta below half a unit of the last decimal prints as 0.00: nothing a policy can send.
PRECISION = 0.5 * 10.0**-DECIMALS

_ROT_KEYS = ("z", "x", "y")  # the order of the ZXY Euler angles, as written by format_action
_VEC_KEYS = ("x", "y", "z")
_SIGNED_AXES = ("x", "-x", "y", "-y", "z", "-z")


@dataclass(frozen=True)
class UpdatePose:
    """``update_pose``: each field is ``None`` or a dict of floats (rotate: z/x/y degrees; translate and
    scale: x/y/z in units of the current size), exactly what ``pose.apply_update_pose`` takes."""

    rotate: dict | None = None
    translate: dict | None = None
    scale: dict | None = None
    name: str = "update_pose"


@dataclass(frozen=True)
class PermuteAxis:
    """``permute_axis``: the signed source axes that become the new local x and z (paper Eq. 6)."""

    x: str
    z: str
    name: str = "permute_axis"


@dataclass(frozen=True)
class SwitchObs:
    """``switch_obs``: change the next observation's rendering mode; the state is untouched."""

    mode: str = "permute_axis"
    name: str = "switch_obs"


@dataclass(frozen=True)
class Stop:
    """``stop``: end the episode."""

    name: str = "stop"


Action = Union[UpdatePose, PermuteAxis, SwitchObs, Stop]

_OPEN = re.compile(r"<\s*([A-Za-z_][A-Za-z0-9_]*)\s*>")
_ANY_TAG = re.compile(r"</?\s*[A-Za-z_][A-Za-z0-9_]*\s*>")
_EXAMPLE = "e.g. <update_pose>{\"rotate\":{\"z\":5.0}}</update_pose> or <stop>{}</stop>"


def _quote(value) -> str:
    """``value`` as printable ASCII (``ascii()``: quoted, non-ASCII escaped), cut to ``MAX_QUOTE_CHARS``."""
    s = ascii(value)
    return s if len(s) <= MAX_QUOTE_CHARS else s[: MAX_QUOTE_CHARS - 3] + "..."


def _cut(name: str) -> str:
    """A tag name (ASCII by the tag pattern) cut to ``MAX_QUOTE_CHARS``."""
    return name if len(name) <= MAX_QUOTE_CHARS else name[: MAX_QUOTE_CHARS - 3] + "..."


def parse_action(text: str) -> Action:
    """Parse one action text. Raises ``ActionError`` (message = the reason) for anything invalid.

    Example:
        >>> parse_action('<permute_axis>{"x":"-y","z":"x"}</permute_axis>')
        PermuteAxis(x='-y', z='x', name='permute_axis')
        >>> parse_action("<fly>{}</fly>")
        Traceback (most recent call last):
        ...
        gizmo_gym.errors.ActionError: unknown action <fly>; use one of update_pose, permute_axis, switch_obs, stop
    """
    if not isinstance(text, str):
        raise ActionError(f"an action must be text, got {type(text).__name__}")
    if len(text) > MAX_ACTION_CHARS:
        raise ActionError(f"action text is {len(text)} characters; the limit is {MAX_ACTION_CHARS}")
    s = text.strip()
    if not s:
        raise ActionError(f"empty output: write exactly one action tag, {_EXAMPLE}")
    m = _OPEN.match(s)
    if m is None:
        if _ANY_TAG.search(s):
            raise ActionError("text outside the action tag: write only the tag, nothing before or after it")
        raise ActionError(f"no action tag found: write exactly one tag, {_EXAMPLE}")
    name = m.group(1)
    if name not in ACTION_NAMES:
        raise ActionError(f"unknown action <{_cut(name)}>; use one of {', '.join(ACTION_NAMES)}")
    close = re.compile(r"<\s*/\s*" + name + r"\s*>")
    c = close.search(s, m.end())
    if c is None:
        raise ActionError(f"unclosed tag <{name}>: end the action with </{name}>")
    body, rest = s[m.end() : c.start()], s[c.end() :]
    if _ANY_TAG.search(body) or _ANY_TAG.search(rest):
        raise ActionError("several tags: emit exactly one action tag per turn")
    if rest.strip():
        raise ActionError(f"text outside the action tag after </{name}>: write only the tag")
    if name == "switch_obs":
        mode = body.strip()
        if mode not in SWITCH_OBS_MODES:
            raise ActionError(f"switch_obs body must be one of {list(SWITCH_OBS_MODES)}, got {_quote(mode)}")
        return SwitchObs(mode=mode)
    payload = _json_object(name, body)
    if name == "stop":
        if payload:
            raise ActionError(f"stop takes an empty object {{}}, got keys {_quote(sorted(payload))}")
        return Stop()
    if name == "permute_axis":
        return _permute_axis(payload)
    return _update_pose(payload)


def _json_object(name: str, body: str) -> dict:
    if not body.strip():
        raise ActionError(f"empty body: <{name}> needs a JSON object, e.g. <{name}>{{...}}</{name}>")

    def no_constants(c: str):
        raise ActionError(f"{c} is not allowed in <{name}>: use finite numbers")

    def no_duplicates(pairs):
        keys = [k for k, _ in pairs]
        dup = {k for k in keys if keys.count(k) > 1}
        if dup:
            raise ActionError(f"duplicate key {_quote(sorted(dup)[0])} in <{name}>")
        return dict(pairs)

    try:
        obj = json.loads(body, parse_constant=no_constants, object_pairs_hook=no_duplicates)
    except ActionError:
        raise
    except (ValueError, RecursionError) as e:
        msg = getattr(e, "msg", None) or "not valid JSON"
        raise ActionError(f"malformed JSON in <{name}>: {msg}") from None
    if not isinstance(obj, dict):
        raise ActionError(f"<{name}> body must be a JSON object {{...}}, got {type(obj).__name__}")
    return obj


def _number(field: str, key: str, v) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ActionError(f"{field}.{key} must be a number, got {json.dumps(v)[:30]}")
    try:
        f = float(v)
    except OverflowError:
        f = math.inf
    if not math.isfinite(f):
        raise ActionError(f"{field}.{key} must be a finite number")
    return f


def _field(field: str, raw, keys: tuple[str, ...]) -> dict:
    if not isinstance(raw, dict):
        raise ActionError(f"{field} must be a JSON object like {{\"{keys[0]}\": 0.1}}")
    extra = set(raw) - set(keys) - ({"order"} if field == "rotate" else set())
    if extra:
        raise ActionError(f"unknown key {_quote(sorted(extra)[0])} in {field}; allowed: {', '.join(keys)}")
    if field == "rotate" and "order" in raw and raw["order"] != "ZXY":
        raise ActionError(f"rotate.order must be \"ZXY\", got {json.dumps(raw['order'])[:20]}")
    out = {k: _number(field, k, raw[k]) for k in keys if k in raw}
    if not out:
        raise ActionError(f"{field} is empty: give at least one of {', '.join(keys)}")
    return out


def _update_pose(payload: dict) -> UpdatePose:
    extra = set(payload) - {"rotate", "translate", "scale"}
    if extra:
        raise ActionError(f"unknown key {_quote(sorted(extra)[0])} in update_pose; allowed: rotate, translate, scale")
    if not payload:
        raise ActionError("update_pose needs at least one of rotate, translate, scale")
    fields = {
        "rotate": _field("rotate", payload["rotate"], _ROT_KEYS) if "rotate" in payload else None,
        "translate": _field("translate", payload["translate"], _VEC_KEYS) if "translate" in payload else None,
        "scale": _field("scale", payload["scale"], _VEC_KEYS) if "scale" in payload else None,
    }
    vec = lambda d, keys: [float((d or {}).get(k, 0.0)) for k in keys]  # noqa: E731
    try:
        _pose.check_update_bounds(vec(fields["rotate"], _ROT_KEYS), vec(fields["translate"], _VEC_KEYS), vec(fields["scale"], _VEC_KEYS))
    except PoseError as e:
        raise ActionError(str(e)) from None
    return UpdatePose(**fields)


def _permute_axis(payload: dict) -> PermuteAxis:
    if set(payload) != {"x", "z"}:
        extra = set(payload) - {"x", "z"}
        if extra:
            raise ActionError(f"unknown key {_quote(sorted(extra)[0])} in permute_axis; give exactly x and z")
        raise ActionError("permute_axis needs both x and z, e.g. {\"x\":\"-y\",\"z\":\"x\"}")
    x, z = payload["x"], payload["z"]
    for k, v in (("x", x), ("z", z)):
        if v not in _SIGNED_AXES:
            raise ActionError(f"permute_axis.{k} must be one of {', '.join(_SIGNED_AXES)}, got {json.dumps(v)[:20]}")
    if x.lstrip("-") == z.lstrip("-"):
        raise ActionError(f"permute_axis x={x} and z={z} are parallel; they must be perpendicular axes")
    return PermuteAxis(x=x, z=z)


def _fmt(v: float) -> str:
    return f"{round(float(v), DECIMALS) + 0.0:.{DECIMALS}f}"  # + 0.0 turns -0.0 into 0.0


def _fmt_field(d: Mapping[str, float], keys: tuple[str, ...], order: bool) -> str:
    parts = [f'"{k}":{_fmt(d[k])}' for k in keys if k in d]
    if order:
        parts.append('"order":"ZXY"')
    return "{" + ",".join(parts) + "}"


def format_action(action: Action) -> str:
    """Canonical text of an action, numbers at two decimals; ``parse_action`` of it returns the action
    with its numbers rounded to two decimals, and formatting that again gives the same text.

    Raises ``ActionError`` if the rounded action is invalid (e.g. a value beyond its bound).

    Example:
        >>> format_action(UpdatePose(rotate={"z": 8.254}, translate={"x": 0.1}))
        '<update_pose>{"rotate":{"z":8.25,"order":"ZXY"},"translate":{"x":0.10}}</update_pose>'
    """
    if isinstance(action, UpdatePose):
        parts = []
        if action.rotate:
            parts.append('"rotate":' + _fmt_field(action.rotate, _ROT_KEYS, order=True))
        if action.translate:
            parts.append('"translate":' + _fmt_field(action.translate, _VEC_KEYS, order=False))
        if action.scale:
            parts.append('"scale":' + _fmt_field(action.scale, _VEC_KEYS, order=False))
        text = "<update_pose>{" + ",".join(parts) + "}</update_pose>"
    elif isinstance(action, PermuteAxis):
        text = f'<permute_axis>{{"x":"{action.x}","z":"{action.z}"}}</permute_axis>'
    elif isinstance(action, SwitchObs):
        text = f"<switch_obs>{action.mode}</switch_obs>"
    elif isinstance(action, Stop):
        text = "<stop>{}</stop>"
    else:
        raise ActionError(f"not an action: {action!r}")
    parse_action(text)  # the formatter never emits what the parser would reject
    return text


def action_to_dict(action: Action) -> dict:
    """Plain-Python description of a parsed action (JSON-serialisable)."""
    if isinstance(action, UpdatePose):
        return {"name": action.name, "rotate": action.rotate, "translate": action.translate, "scale": action.scale}
    if isinstance(action, PermuteAxis):
        return {"name": action.name, "x": action.x, "z": action.z}
    if isinstance(action, SwitchObs):
        return {"name": action.name, "mode": action.mode}
    return {"name": action.name}


def apply_action(state: _pose.PoseState, action: Action) -> _pose.PoseState:
    """The state after a parsed action: Eq. 5 for ``update_pose``, Eq. 6 for ``permute_axis``, unchanged
    for ``switch_obs`` and ``stop``. Raises ``PoseError`` when the result would leave the size bounds.
    The env's ``step`` and every pose-level simulation (the expert's injection check) call this."""
    if isinstance(action, UpdatePose):
        return _pose.apply_update_pose(state, action.rotate, action.translate, action.scale)
    if isinstance(action, PermuteAxis):
        return _pose.apply_permute_axis(state, action.x, action.z)
    return state

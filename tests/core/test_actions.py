"""The action grammar: a table of valid and invalid strings, round trips, and fuzzing."""

import json
import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gizmo_gym.actions import (
    ActionError,
    PermuteAxis,
    Stop,
    SwitchObs,
    UpdatePose,
    format_action,
    parse_action,
)
from gizmo_gym.pose import AXIS_PERMUTATIONS

VALID = [
    ('<update_pose>{"rotate":{"z":8.25,"x":-2.50,"y":3.10,"order":"ZXY"},"translate":{"x":0.10,"y":-0.04,"z":0.02},"scale":{"x":0.05,"y":-0.03,"z":0.02}}</update_pose>',
     UpdatePose(rotate={"z": 8.25, "x": -2.5, "y": 3.1}, translate={"x": 0.1, "y": -0.04, "z": 0.02}, scale={"x": 0.05, "y": -0.03, "z": 0.02})),
    ('<update_pose>{"translate":{"y":1}}</update_pose>', UpdatePose(translate={"y": 1.0})),
    ('  \n<update_pose> {"scale": {"x": -0.9}} </update_pose>\n', UpdatePose(scale={"x": -0.9})),
    ('<update_pose>{"rotate":{"x":-180,"order":"ZXY"}}</update_pose>', UpdatePose(rotate={"x": -180.0})),
    ('<permute_axis>{"x":"-y","z":"x"}</permute_axis>', PermuteAxis(x="-y", z="x")),
    ('<permute_axis>{"z":"z","x":"x"}</permute_axis>', PermuteAxis(x="x", z="z")),
    ("<switch_obs>permute_axis</switch_obs>", SwitchObs()),
    ("<switch_obs> permute_axis </switch_obs>", SwitchObs()),
    ("<stop>{}</stop>", Stop()),
    ("<stop> { } </stop>", Stop()),
]

INVALID = [
    ("", "empty output"),
    ("   ", "empty output"),
    ("stop", "no action tag"),
    ("<fly>{}</fly>", "unknown action <fly>"),
    ("<stop>{}</stop><stop>{}</stop>", "several tags"),
    ('<update_pose>{"rotate":{"z":1}}</update_pose> <stop>{}</stop>', "several tags"),
    ("I think: <stop>{}</stop>", "text outside"),
    ("<stop>{}</stop> done", "text outside"),
    ("<stop>{}", "unclosed tag <stop>"),
    ("<update_pose>{\"rotate\":{\"z\":1}}", "unclosed tag <update_pose>"),
    ("<update_pose></update_pose>", "empty body"),
    ("<stop></stop>", "empty body"),
    ("<permute_axis> </permute_axis>", "empty body"),
    ("<update_pose>{rotate:1}</update_pose>", "malformed JSON"),
    ('<update_pose>{"rotate":{"z":1},}</update_pose>', "malformed JSON"),
    ("<update_pose>[1, 2]</update_pose>", "must be a JSON object"),
    ('<update_pose>{"spin":{"z":1}}</update_pose>', "unknown key 'spin'"),
    ('<update_pose>{"rotate":{"w":1}}</update_pose>', "unknown key 'w' in rotate"),
    ('<update_pose>{"translate":{"x":1,"q":2}}</update_pose>', "unknown key 'q' in translate"),
    ('<update_pose>{"rotate":{"z":"5"}}</update_pose>', "must be a number"),
    ('<update_pose>{"rotate":{"z":true}}</update_pose>', "must be a number"),
    ('<update_pose>{"rotate":{"z":null}}</update_pose>', "must be a number"),
    ('<update_pose>{"rotate":{"z":NaN}}</update_pose>', "NaN is not allowed"),
    ('<update_pose>{"rotate":{"z":Infinity}}</update_pose>', "Infinity is not allowed"),
    ('<update_pose>{"scale":{"z":1e400}}</update_pose>', "finite number"),
    ('<update_pose>{"rotate":{"z":180.5}}</update_pose>', "outside [-180, 180]"),
    ('<update_pose>{"translate":{"x":-11}}</update_pose>', "outside [-10, 10]"),
    ('<update_pose>{"scale":{"y":-0.91}}</update_pose>', "outside [-0.9, 9]"),
    ('<update_pose>{"rotate":{"z":1,"order":"XYZ"}}</update_pose>', 'order must be "ZXY"'),
    ('<update_pose>{"rotate":{"order":"ZXY"}}</update_pose>', "rotate is empty"),
    ("<update_pose>{}</update_pose>", "at least one of rotate"),
    ('<update_pose>{"rotate":5}</update_pose>', "rotate must be a JSON object"),
    ('<update_pose>{"rotate":{"z":1},"rotate":{"z":2}}</update_pose>', "duplicate key"),
    ('<permute_axis>{"x":"x","z":"-x"}</permute_axis>', "parallel"),
    ('<permute_axis>{"x":"up","z":"x"}</permute_axis>', "permute_axis.x must be one of"),
    ('<permute_axis>{"x":"+y","z":"x"}</permute_axis>', "permute_axis.x must be one of"),
    ('<permute_axis>{"x":"y"}</permute_axis>', "needs both x and z"),
    ('<permute_axis>{"x":"y","z":"x","y":"z"}</permute_axis>', "unknown key 'y'"),
    ("<switch_obs>orbit</switch_obs>", "switch_obs body must be one of"),
    ("<switch_obs></switch_obs>", "switch_obs body must be one of"),
    ('<stop>{"now":true}</stop>', "stop takes an empty object"),
    ("<stop>{}</stop>" + " " * 3000, "the limit is"),
]


@pytest.mark.parametrize("text,expected", VALID)
def test_valid(text, expected):
    assert parse_action(text) == expected


@pytest.mark.parametrize("text,reason", INVALID)
def test_invalid_with_reason(text, reason):
    with pytest.raises(ActionError) as err:
        parse_action(text)
    assert reason in str(err.value)


@pytest.mark.parametrize("text, reason", [
    ('<update_pose>{"%s":{"z":1}}</update_pose>' % ("k" * 2000),
     "unknown key 'kkkkkkkkkkkkkkkkkkkkkkkkkkkkkkkkkkkk... in update_pose; allowed: rotate, translate, scale"),
    ('<update_pose>{"scale":{"%s":1}}</update_pose>' % ("\u00e9" * 100),
     "unknown key '\\xe9\\xe9\\xe9\\xe9\\xe9\\xe9\\xe9\\xe9\\xe9... in scale; allowed: x, y, z"),
    ("<%s>{}</%s>" % ("t" * 900, "t" * 900),
     "unknown action <" + "t" * 37 + "...>; use one of update_pose, permute_axis, switch_obs, stop"),
    ('<stop>{"b":1,"a":2}</stop>', "stop takes an empty object {}, got keys ['a', 'b']"),  # short text stays whole
    ('<stop>{"%s":1}</stop>' % ("q" * 500), "stop takes an empty object {}, got keys ['" + "q" * 35 + "..."),
    ("<switch_obs>%s</switch_obs>" % ("o" * 500), "switch_obs body must be one of ['permute_axis'], got '" + "o" * 36 + "..."),
    ('<permute_axis>{"x":"y","z":"x","%s":0}</permute_axis>' % ("w" * 99),
     "unknown key '" + "w" * 36 + "... in permute_axis; give exactly x and z"),
    ('<update_pose>{"%s":1,"%s":2}</update_pose>' % ("d" * 50, "d" * 50), "duplicate key '" + "d" * 36 + "... in <update_pose>"),
])
def test_quoted_model_text_is_cut_to_max_quote_chars(text, reason):
    from gizmo_gym.actions import MAX_QUOTE_CHARS

    with pytest.raises(ActionError) as e:
        parse_action(text)
    assert str(e.value) == reason and str(e.value).isascii() and MAX_QUOTE_CHARS == 40


def test_non_string_rejected():
    for bad in (None, 3, b"<stop>{}</stop>", ["<stop>{}</stop>"]):
        with pytest.raises(ActionError):
            parse_action(bad)


def test_every_permutation_round_trips():
    for x, z in AXIS_PERMUTATIONS:
        a = PermuteAxis(x=x, z=z)
        assert parse_action(format_action(a)) == a


finite = st.floats(min_value=-9.0, max_value=9.0, allow_nan=False)


@st.composite
def update_actions(draw):
    fields = {}
    for name, keys, lo, hi in (("rotate", "zxy", -180, 180), ("translate", "xyz", -10, 10), ("scale", "xyz", -0.9, 9)):
        if draw(st.booleans()):
            sub = draw(st.lists(st.sampled_from(keys), min_size=1, max_size=3, unique=True))
            fields[name] = {k: draw(st.floats(min_value=lo, max_value=hi, allow_nan=False)) for k in sub}
    if not fields:
        fields["rotate"] = {"z": draw(st.floats(min_value=-180, max_value=180))}
    return UpdatePose(**fields)


@settings(max_examples=400, deadline=None)
@given(update_actions())
def test_format_parse_round_trip_at_two_decimals(a):
    text = format_action(a)
    b = parse_action(text)
    for f in ("rotate", "translate", "scale"):
        da, db = getattr(a, f), getattr(b, f)
        assert (da is None) == (db is None)
        if da:
            assert set(da) == set(db)
            for k in da:
                assert db[k] == round(da[k], 2) + 0.0 or math.isclose(db[k], round(da[k], 2), abs_tol=1e-12)
    assert format_action(b) == text  # idempotent


@settings(max_examples=800, deadline=None)
@given(st.text(max_size=200))
def test_random_text_raises_only_action_error(text):
    try:
        parse_action(text)
    except ActionError as e:
        assert str(e)


json_values = st.recursive(
    st.none() | st.booleans() | st.floats() | st.integers() | st.text(max_size=5),
    lambda c: st.lists(c, max_size=3) | st.dictionaries(st.sampled_from(["x", "y", "z", "rotate", "translate", "scale", "order", "q"]), c, max_size=4),
    max_leaves=12,
)


@settings(max_examples=800, deadline=None)
@given(st.sampled_from(["update_pose", "permute_axis", "stop", "switch_obs", "fly"]), json_values)
def test_structured_fuzz_raises_only_action_error(tag, payload):
    try:
        body = json.dumps(payload, allow_nan=True)
    except (ValueError, OverflowError):
        return
    try:
        a = parse_action(f"<{tag}>{body}</{tag}>")
    except ActionError as e:
        assert str(e)
    else:
        assert a.name == tag
        format_action(a)  # whatever parses also formats


@settings(max_examples=500, deadline=None)
@given(st.text(alphabet='<>/{}":,.-0123456789 xyzupdate_posrtcmvbhfl', max_size=120))
def test_grammar_alphabet_fuzz(text):
    try:
        parse_action(text)
    except ActionError:
        pass

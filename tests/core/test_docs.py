"""The invalid-action table in docs/core.md says exactly what the parser says."""

from pathlib import Path

import pytest

from gizmo_gym.actions import ActionError, parse_action

DOC = Path(__file__).resolve().parents[2] / "docs" / "core.md"


def rows():
    text = DOC.read_text()
    block = text.split("<!-- invalid-actions:start -->")[1].split("<!-- invalid-actions:end -->")[0]
    for line in block.strip().splitlines()[2:]:
        cells = line.strip().strip("|").split(" | ")
        yield cells[0].strip().strip("`"), cells[1].strip()


@pytest.mark.parametrize("text,message", list(rows()))
def test_documented_message(text, message):
    with pytest.raises(ActionError) as e:
        parse_action(text)
    assert str(e.value) == message

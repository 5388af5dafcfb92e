"""Suite-wide rules: real-data tests must run wherever the real data is.

A test that reads ``../shared/realdata`` (next to the checkout) declares it with a ``skipif`` whose reason names
``shared/realdata``. A user's fresh clone has no ``../shared``: those tests skip. Where the folder is present
(CI and every developer machine), a skip of such a test is turned into a failure, and the terminal summary lists
which real-data tests ran and how they ended, so a silently skipped real-data check cannot pass for a run one.
"""

from __future__ import annotations

from pathlib import Path

import pytest

REALDATA = Path(__file__).resolve().parents[1].parent / "shared" / "realdata"
"""``../shared/realdata`` beside the checkout."""

_MARK = "realdata"
_outcomes: dict[str, str] = {}


def _needs_realdata(item: pytest.Item) -> bool:
    return any(_MARK in str(m.kwargs.get("reason", "")) for m in item.iter_markers("skipif"))


def pytest_configure(config):
    config.addinivalue_line("markers", f"{_MARK}: reads ../shared/realdata (added from the test's skipif reason)")


def pytest_collection_modifyitems(config, items):
    for item in items:
        if _needs_realdata(item):
            item.add_marker(_MARK)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    report = outcome.get_result()
    if item.get_closest_marker(_MARK) is None:
        return
    if report.skipped and REALDATA.is_dir():
        reason = report.longrepr[2] if isinstance(report.longrepr, tuple) else str(report.longrepr)
        report.outcome = "failed"
        report.longrepr = (f"real-data test skipped although {REALDATA} is present ({reason}): "
                           f"a skip here would hide a real-data check")
    if report.when == "call" or report.outcome != "passed":
        _outcomes[item.nodeid] = report.outcome


def pytest_terminal_summary(terminalreporter):
    if not _outcomes:
        return
    where = "present" if REALDATA.is_dir() else "absent (fresh clone: real-data tests skip)"
    terminalreporter.section(f"real-data tests ({REALDATA}: {where})")
    for nodeid, result in sorted(_outcomes.items()):
        terminalreporter.write_line(f"{result:8s} {nodeid}")

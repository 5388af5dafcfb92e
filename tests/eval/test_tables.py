"""trainers.tables: row statistics at their boundaries, one loop behind the Markdown / HTML / CSV tables,
cell formats, and the table of several runs."""

import pytest

from trainers.tables import (
    COLUMNS, combined_markdown, csv_table, format_cell, format_html, format_markdown, table_rows,
)


def _metrics(rel, rot, add=None):
    add = rel * 0.2 if add is None else add
    return {"add_sb_m": add, "add_sb_rel": rel, "add_sb_true_m": add + 0.001, "iou_3d": 1 - rel, "giou_3d": 1 - 2 * rel,
            "rotation_error_deg": rot}


def _episode(init, dataset, rel0, rel, rot, symmetric=False, turns=3, stopped=True, invalid=0, reward=0.5):
    return {"initializer": init, "dataset": dataset, "symmetric": symmetric, "initial_metrics": _metrics(rel0, 40.0),
            "final_metrics": _metrics(rel, rot), "turns": turns, "stopped": stopped, "invalid_actions": invalid,
            "reward": reward}


EPISODES = [
    _episode("boxer", "a", 0.30, 0.01, 5.0, turns=2, reward=0.9),
    _episode("boxer", "a", 0.40, 0.05, 7.0, turns=4, stopped=False, invalid=1, reward=0.0),
    _episode("boxer", "b", 0.20, 0.2, 90.0, symmetric=True, turns=6, reward=0.3),
    _episode("sam3d", "a", 0.25, 0.08, 1.0, turns=1, reward=0.7),
]


def test_rows_count_add_sb_strictly_below_k_and_rotation_on_asymmetric_objects_only():
    rows = table_rows(EPISODES)
    assert list(rows) == ["boxer", "sam3d"] and list(rows["boxer"]["datasets"]) == ["a", "b"]
    after = rows["boxer"]["after"]
    assert after["n"] == 3
    # add_sb_rel 0.01, 0.05, 0.2: a value equal to k is not a success
    assert after["add_sb_at_0.1"] == pytest.approx(2 / 3)
    assert after["add_sb_at_0.05"] == pytest.approx(1 / 3)
    assert after["add_sb_at_0.01"] == 0.0
    assert after["add_sb_m"] == pytest.approx((0.01 + 0.05 + 0.2) * 0.2 / 3)
    # rotation: the symmetric episode (90 deg) is left out; 5.0 deg counts for Rot@5
    assert after["n_asym"] == 2 and after["rot_err_deg"] == pytest.approx(6.0) and after["rot_at_5"] == 0.5
    assert after["mean_turns"] == 4.0 and after["stop_rate"] == pytest.approx(2 / 3)
    assert after["invalid_rate"] == pytest.approx(1 / 12)  # invalid actions / actions
    assert after["mean_reward"] == pytest.approx(0.4)
    before = rows["boxer"]["before"]
    assert before["add_sb_at_0.1"] == 0.0 and before["rot_err_deg"] == 40.0 and before["mean_turns"] is None
    b = rows["boxer"]["datasets"]["b"]["after"]
    assert b["n"] == 1 and b["rot_err_deg"] is None and b["rot_at_5"] is None and b["mean_reward"] == 0.3


def test_cells_print_rates_as_percent_and_none_as_a_dash():
    assert [format_cell(k, v) for k, v in (("n", 3), ("add_sb_m", 0.012345), ("add_sb_at_0.05", 1 / 3), ("rot_at_5", 0.5),
                                           ("rot_err_deg", 6.0), ("mean_turns", 4.0), ("iou_3d", 0.98765),
                                           ("mean_reward", None))] == \
        ["3", "0.0123", "33.3%", "50.0%", "6.00", "4.00", "0.988", "–"]


def test_markdown_html_and_csv_come_from_the_same_lines():
    rows = table_rows(EPISODES)
    md = format_markdown(rows, "icp").splitlines()
    header = "| initializer | dataset | row | " + " | ".join(h for _, h in COLUMNS) + " |"
    assert md[0] == header and md[1] == "|" + "---|" * (3 + len(COLUMNS))
    labels = [tuple(c.strip() for c in line.split("|")[1:4]) for line in md[2:]]
    # boxer has two data sets: its groups are all, a, b; sam3d has one: only all
    assert labels == [("boxer", "all", "before refinement"), ("boxer", "all", "icp"), ("boxer", "a", "before refinement"),
                      ("boxer", "a", "icp"), ("boxer", "b", "before refinement"), ("boxer", "b", "icp"),
                      ("sam3d", "all", "before refinement"), ("sam3d", "all", "icp")]
    assert md[3] == "| boxer | all | icp | 3 | 0.0173 | 66.7% | 33.3% | 0.0% | 0.913 | 0.827 | 6.00 | 50.0% | 4.00 | 66.7% | 8.3% | 0.400 |"
    page = format_html(rows, "icp")
    trs = page.split("\n")[1:-1]
    assert len(trs) == len(md) - 2
    for line, tr in zip(md[2:], trs):
        cells = [c.strip() for c in line.split("|")[1:-1]]
        start = '<tr class="after">' if cells[2] == "icp" else "<tr>"
        assert tr == start + "".join(f"<td>{c}</td>" for c in cells) + "</tr>"
    assert len(format_markdown(rows, "icp", per_dataset=False).splitlines()) == 2 + 4  # overall rows only
    csv = csv_table(rows, "icp")
    # the CSV keeps a data set's group even when it is the only one
    assert [tuple(r[:3]) for r in csv[1:]] == labels[:6] + [("sam3d", "all", "before refinement"), ("sam3d", "all", "icp"),
                                                            ("sam3d", "a", "before refinement"), ("sam3d", "a", "icp")]
    assert csv[0][3:] == [k for k, _ in COLUMNS] + ["add_sb_median_m", "add_sb_true_m", "rot_err_median_deg", "n_asym"]
    assert csv[1][3 + [k for k, _ in COLUMNS].index("mean_turns")] == ""  # None -> empty cell
    assert csv[2][3 + [k for k, _ in COLUMNS].index("mean_turns")] == 4.0


def test_the_table_of_several_runs_shows_the_before_row_once_per_initializer():
    rows = table_rows(EPISODES)
    noop = table_rows([dict(e, final_metrics=e["initial_metrics"]) for e in EPISODES if e["initializer"] == "boxer"])
    runs = [{"meta": {"policy": "icp"}, "initializers": rows}, {"meta": {"policy": "noop"}, "initializers": noop}]
    lines = combined_markdown(runs).splitlines()
    assert lines[0].startswith("| initializer | policy | n | ADD-SB (m) |")
    assert [tuple(c.strip() for c in line.split("|")[1:3]) for line in lines[2:]] == [
        ("boxer", "before refinement"), ("boxer", "icp"), ("boxer", "noop"), ("sam3d", "before refinement"), ("sam3d", "icp")]
    assert lines[3].split("|")[6].strip() == "33.3%" and lines[4].split("|")[6].strip() == "0.0%"  # @0.05 of icp, noop

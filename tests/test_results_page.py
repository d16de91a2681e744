"""docs/results.md is what ``python -m minimotovla report`` writes from the committed result files.

The drift test renders the page from ``results/`` and compares it with the committed page; the others read
the same numbers a second way (``table.csv``, the runs' summaries by hand) and check the command's bad-input
and ``--check`` behaviour on a copy of the result files.
"""
from __future__ import annotations

import csv
import json
import math
import re
import shutil
import statistics
from pathlib import Path

import pytest

from minimotovla.__main__ import main as cli
from minimotovla.evaluate.results_page import PageSettings, render

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "results"
PAGE = REPO / "docs" / "results.md"
EXPERIMENT = RESULTS / "experiment" / "frozen150_boxes"
LIVE = ("experiment", "stage0", "stage1", "transfer", "classroom", "readout", "speed", "floor", "instruction",
        "grounding")   # the folders the page reads


def _section(text: str, number: int) -> str:
    return text.split(f"\n## {number}. ", 1)[1].split("\n## ", 1)[0]


def _table(section: str) -> dict:
    """{first cell: [other cells]} of the first Markdown table in ``section``."""
    lines = section.splitlines()
    start = next(k for k, line in enumerate(lines) if line.startswith("| "))
    rows = [line for line in lines[start:] if line.startswith("|")]
    rows = rows[:next((k for k, line in enumerate(lines[start:]) if not line.startswith("|")), len(rows))]
    return {cells[0]: cells[1:] for cells in ([c.strip() for c in r.strip("|").split("|")] for r in rows[2:])}


@pytest.fixture()
def copy(tmp_path) -> Path:
    """A scratch repository with the page's input folders copied into tmp/results."""
    for name in LIVE:
        shutil.copytree(RESULTS / name, tmp_path / "results" / name)
    return tmp_path


def test_the_committed_page_is_what_the_command_writes():
    text = render(PageSettings(RESULTS, PAGE))
    assert PAGE.read_text() == text, "docs/results.md drifted from results/: run `python -m minimotovla report`"
    assert "/tmp/" not in text and "/work/" not in text and str(REPO) not in text   # no path from inside a file


def test_the_main_table_matches_table_csv():
    table = _table(_section(PAGE.read_text(), 1))
    with open(EXPERIMENT / "table.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 11 and set(table) >= {r["row"] for r in rows}
    cols = [c[:-5] for c in rows[0] if c.endswith(" mean")]
    for r in rows:
        cells = table[r["row"]]
        for c, cell in zip(cols, cells):
            m, s = (float(x) for x in cell.split(" ± "))
            assert abs(m - 100 * float(r[f"{c} mean"])) < 0.06 and abs(s - 100 * float(r[f"{c} se"])) < 0.06, (r["row"], c)
        assert cells[len(cols)] == r["paper_simpler_avg"] and cells[len(cols) + 1] == r["seeds"].replace(" ", ",")


def test_the_se_of_a_difference_by_hand():
    """MotoVLA (R + H) minus pi0 (B) on knock_over_can, from the three summaries of each row."""
    def seeds(row):
        return [json.loads((EXPERIMENT / "runs" / row / f"seed{k}_boxes" / "summary.json").read_text())
                ["tasks"]["knock_over_can"]["success"] for k in range(3)]

    a, b = seeds("motovla-rh"), seeds("pi0")
    se_a, se_b = statistics.stdev(a) / math.sqrt(3), statistics.stdev(b) / math.sqrt(3)
    assert (round(100 * statistics.mean(a), 1), round(100 * se_a, 1)) == (33.3, 8.3)    # the README's numbers
    assert (round(100 * statistics.mean(b), 1), round(100 * se_b, 1)) == (8.3, 2.4)
    d, se = statistics.mean(a) - statistics.mean(b), math.sqrt(se_a ** 2 + se_b ** 2)
    cell = _table(_section(PAGE.read_text(), 2))["MotoVLA (R + H)"][1]
    assert cell == f"{100 * d:+.1f} ± {100 * se:.1f} ({d / se:+.1f} s.e.)" == "+25.0 ± 8.7 (+2.9 s.e.)"


def test_bad_input_is_one_error_line_and_exit_2(copy, capsys):
    res = copy / "results"
    before = sorted(p.relative_to(copy) for p in copy.rglob("*"))
    cases = [
        ["--results", str(copy / "no_such_folder"), "--out", str(copy / "page.md")],
        ["--results", str(res), "--out", str(res / "page.md")],
        ["--results", str(res), "--out", str(res / "experiment" / "frozen150_boxes" / "results.json")],
    ]
    for args in cases:
        assert cli(["report", *args]) == 2, args
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("error:"), err
    assert sorted(p.relative_to(copy) for p in copy.rglob("*")) == before          # nothing written
    (res / "stage1" / "offline_motovla-rh_frozen_vlm.json").unlink()
    assert cli(["report", "--results", str(res), "--out", str(copy / "page.md")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and re.match(r"error: missing input file results/stage1/offline_motovla-rh_frozen_vlm\.json",
                                      err[0]), err
    assert not (copy / "page.md").exists()


def test_check_detects_a_changed_page(copy, capsys):
    res, page = copy / "results", copy / "docs" / "results.md"
    args = ["report", "--results", str(res), "--out", str(page)]
    assert cli([*args, "--check"]) == 1                                            # no page yet
    assert cli(args) == 0 and page.read_text() == PAGE.read_text()                 # same layout: the same page
    capsys.readouterr()
    assert cli([*args, "--check"]) == 0
    page.write_text(page.read_text().replace("55.6 ± 2.5", "56.6 ± 2.5", 1))
    assert cli([*args, "--check"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "differs" in err[0]


def test_the_final_transfer_table_joins_the_page_once_its_report_is_there(copy):
    """No ``results/experiment/transfer/results.json``: no section 11. With one (made-up runs, the experiment's own
    report writer), section 11 gives every row and the primary contrasts with their intervals."""
    from dataclasses import replace

    from transfer_fakes import fake_transfer_runs

    from minimotovla.evaluate.experiment import experiment_config
    from minimotovla.evaluate.experiment_report import write_report

    out = copy / "docs" / "results.md"
    final = copy / "results" / "experiment" / "transfer"
    shutil.rmtree(final, ignore_errors=True)
    assert "\n## 11. " not in render(PageSettings(copy / "results", out))
    cfg = replace(experiment_config("transfer", fractions=(), references=()), seeds=(0, 1))
    fake_transfer_runs(final, cfg)
    write_report(final, cfg, "transfer")
    section = _section(render(PageSettings(copy / "results", out)), 11)
    assert section.startswith("The transfer experiment: the final table")
    assert "Training seeds with every row evaluated: 0, 1 of 0, 1" in section
    assert set(_table(section)) == {"pi0 (B)", "MotoVLA (R)", "MotoVLA (R + H)", "MotoVLA (R + H), new tasks' videos left out"}
    assert "| human-video transfer | slide_red_cube_away, press_button_twice, turn_blue_cube | MotoVLA (R + H) |" in section


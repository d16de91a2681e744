"""The project's texts describe the project, not the process that made it.

A reader of the README, the docs, a results folder, a notebook or a docstring should learn what the project
is and what it measured, never which round of work produced it. The scan below reads every committed text
(Markdown, notebooks, Python, the small JSON/CSV result files) and fails on words that narrate the process.
Identifiers such as ``start_new_session`` or pytest's ``scope="session"`` are code, not prose, and are allowed.
"""
from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# words that narrate how the project was made (case-insensitive)
PROCESS_WORDS = [
    r"\bsessions?\b",
    r"\bissues?\b",
    r"\b(first|second|third|fourth|fifth|sixth|seventh|eighth|ninth|tenth|eleventh|twelfth|thirteenth|"
    r"fourteenth|fifteenth)\s+(session|round|pass of work)\b",
    r"\bround of work\b",
    r"\bclosing note\b",
]
# code that contains such a word without being prose about the process
ALLOWED = [
    r"start_new_session",
    r"scope\s*=\s*[\"']session[\"']",
    r"requests\.Session",
]
TEXT_SUFFIXES = {".md", ".py", ".ipynb", ".json", ".csv", ".txt", ".toml", ".yml", ".cfg"}
SKIP = {"tests/test_texts.py"}  # this file names the words it looks for


def committed_texts() -> list[Path]:
    """Every tracked (and not yet ignored, untracked) text file of the repository."""
    out = subprocess.run(["git", "ls-files", "--cached", "--others", "--exclude-standard"], cwd=ROOT,
                         capture_output=True, text=True, check=True).stdout.split()
    return [ROOT / f for f in out if Path(f).suffix in TEXT_SUFFIXES and f not in SKIP and (ROOT / f).is_file()]


def process_words(text: str) -> list[str]:
    """The process words in ``text`` (after removing allowed identifiers), each with a little context."""
    for pattern in ALLOWED:
        text = re.sub(pattern, " ", text)
    hits = []
    for pattern in PROCESS_WORDS:
        for m in re.finditer(pattern, text, flags=re.IGNORECASE):
            hits.append(text[max(0, m.start() - 40): m.end() + 40].replace("\n", " "))
    return hits


def test_the_scan_finds_process_words_and_spares_identifiers():
    assert process_words("measured in the fifth session (see the issue)")
    assert process_words("Latest: the second round of work")
    assert not process_words("subprocess.Popen(cmd, start_new_session=True)")
    assert not process_words('@pytest.fixture(scope="session")')
    assert not process_words("the robot's episode, measured 2026-12-17")


def test_no_text_narrates_how_the_project_was_made():
    if not (ROOT / ".git").exists():
        pytest.skip("not a git checkout")
    bad = []
    for path in committed_texts():
        try:
            text = path.read_text(encoding="utf-8")
        except UnicodeDecodeError:
            continue
        for hit in process_words(text):
            bad.append(f"{path.relative_to(ROOT)}: ...{hit}...")
    assert not bad, f"{len(bad)} places narrate the process, e.g.:\n" + "\n".join(bad[:40])


def readme_results_rows() -> dict[str, list[str]]:
    """The rows of the README's headline table (section "Results"): row name -> its cells."""
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    section = text.split("## Results", 1)[1].split("\n## ", 1)[0]
    rows = {}
    for line in section.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if line.startswith("| ") and len(cells) > 2 and cells[0] != "row":
            rows[cells[0]] = cells[1:]
    return rows


README_COLUMNS = ["in-domain avg", "slide_red_cube_away", "press_button_twice", "turn_blue_cube", "wipe_towel",
                  "knock_over_can", "push_button", "red_cube_in_cup"]   # the README table's columns, in order


def test_the_readme_table_is_the_committed_one():
    """Every cell of the README's headline table is the transfer experiment's committed results.json mean ±
    s.e., in %, and agrees with table.csv (a second file written from the same numbers, rounded to 4 decimals)."""
    import csv
    import json

    folder = ROOT / "results/experiment/transfer"
    committed = {r["row"]: r for r in json.loads((folder / "results.json").read_text())["rows"]}
    with open(folder / "table.csv", newline="") as f:
        table = {r["row"]: r for r in csv.DictReader(f)}
    rows = readme_results_rows()
    assert len(rows) >= 7, "the README's results table has gone"
    for name, cells in rows.items():
        assert name in committed, f"README row {name!r} is not in results.json"
        want = [f"{100 * committed[name][c][0]:.1f} ± {100 * committed[name][c][1]:.1f}" for c in README_COLUMNS]
        assert cells == want, f"README row {name!r} differs from results.json"
        for c in README_COLUMNS:
            assert abs(committed[name][c][0] - float(table[name][c + " mean"])) < 1e-4, f"{name}, {c}: table.csv"


def test_the_readme_headline_quotes_the_recorded_contrasts():
    """The README's answer quotes each primary contrast as recorded: MotoVLA (R + H)'s success on the
    human-video tasks with its interval, and its differences against pi0 (B) and the control."""
    import json

    primary = json.loads((ROOT / "results/experiment/transfer/results.json").read_text())["contrasts"]["primary"]
    head = (ROOT / "README.md").read_text(encoding="utf-8").split("## Results", 1)[1].split("\n## ", 1)[0]
    head = " ".join(head.split())
    human = next(c for c in primary if c["name"].startswith("human-video") and c["row"] == "motovla-rh")
    lo, hi = (100 * x for x in human["ci"])
    assert f"{100 * human['mean']:.1f} % [{lo:.1f}, {hi:.1f}]" in head, "the README's human-video success"
    for d in human["differences"]:
        lo, hi = (100 * x for x in d["ci"])
        assert f"{100 * d['diff']:+.1f} points [{lo:.1f}, {hi:.1f}]" in head, f"the difference against {d['against']}"
    answer = "yes" if all(c["answer"] == "yes" for c in primary if c["name"].startswith("human-video")) else "no"
    assert f"only saw a hand do? In this toy world: {answer}." in head, "the README's answer is not the recorded one"

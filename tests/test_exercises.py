"""Student copies of the notebooks (minimotovla/exercises.py)."""
import argparse
import ast
from pathlib import Path

import nbformat
import pytest

from minimotovla import exercises
from minimotovla.exercises import STUB, ExerciseMarkerError, strip_solutions, student_copy

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.ipynb"))


def _solution_lines(source):
    """The non-blank lines strictly between the markers of one cell."""
    lines, inside = [], False
    for line in source.splitlines():
        if line.strip() == "# BEGIN SOLUTION":
            inside = True
        elif line.strip() == "# END SOLUTION":
            inside = False
        elif inside and line.strip():
            lines.append(line.strip())
    return lines


def test_strip_keeps_indentation_and_surroundings():
    src = "def f(x):\n    y = 1\n    # BEGIN SOLUTION\n    return x + y\n    # END SOLUTION\nprint(f)"
    out, n = strip_solutions(src)
    assert n == 1
    assert out == f"def f(x):\n    y = 1\n    {STUB}\nprint(f)"
    ast.parse(out)


@pytest.mark.parametrize("src, message", [
    ("# BEGIN SOLUTION\nx = 1", "without '# END SOLUTION'"),
    ("x = 1\n# END SOLUTION", "without '# BEGIN SOLUTION'"),
    ("# BEGIN SOLUTION\n# BEGIN SOLUTION\n# END SOLUTION", "inside an open block"),
])
def test_unmatched_markers_are_clear_errors(src, message):
    with pytest.raises(ExerciseMarkerError, match=message):
        strip_solutions(src, "nb.ipynb, cell 3")


def test_student_copy_clears_outputs():
    nb = nbformat.v4.new_notebook(cells=[nbformat.v4.new_code_cell("# BEGIN SOLUTION\nx = 42\n# END SOLUTION")])
    nb.cells[0].outputs = [nbformat.v4.new_output("stream", text="42")]
    nb.cells[0].execution_count = 1
    copy, n = student_copy(nb)
    assert n == 1 and copy.cells[0].outputs == [] and copy.cells[0].execution_count is None
    assert nb.cells[0].source.startswith("# BEGIN")  # the original is untouched


def test_committed_notebooks_have_marked_exercises():
    assert NOTEBOOKS, "no notebooks committed"
    blocks = {p.name: student_copy(nbformat.read(p, as_version=4), p.name)[1] for p in NOTEBOOKS}
    assert sum(blocks.values()) >= 1, blocks
    assert blocks.get("01_flow_matching.ipynb", 0) >= 1, blocks


def test_cli_writes_valid_student_copies(tmp_path, capsys):
    parser = argparse.ArgumentParser()
    exercises.add_arguments(parser)
    assert exercises.main(parser.parse_args(["--out", str(tmp_path)])) == 0
    printed = capsys.readouterr().out
    for src in NOTEBOOKS:
        dst = tmp_path / src.name
        assert dst.exists() and str(dst) in printed
        nb = nbformat.read(dst, as_version=4)
        nbformat.validate(nb)
        original = nbformat.read(src, as_version=4)
        assert len(nb.cells) == len(original.cells)
        code = "\n".join(c.source for c in nb.cells if c.cell_type == "code")
        assert "# BEGIN SOLUTION" not in code and "# END SOLUTION" not in code
        n_blocks = 0
        for mine, theirs in zip(original.cells, nb.cells):
            if theirs.cell_type != "code":
                continue
            ast.parse("\n".join(l for l in theirs.source.splitlines() if not l.lstrip().startswith(("%", "!"))))
            kept = [l.strip() for l in theirs.source.splitlines()]
            left = [l for l in _solution_lines(mine.source) if len(l) >= 8 and l in kept]
            assert not left, f"{src.name}: solution lines left in the student copy: {left}"
            n_blocks += mine.source.count("# BEGIN SOLUTION")
        assert code.count(STUB) == n_blocks


def test_cli_errors_on_an_unmatched_marker(tmp_path):
    bad = nbformat.v4.new_notebook(cells=[nbformat.v4.new_code_cell("# BEGIN SOLUTION\nx = 1")])
    nbformat.write(bad, tmp_path / "bad.ipynb")
    parser = argparse.ArgumentParser()
    exercises.add_arguments(parser)
    args = parser.parse_args(["--notebooks", str(tmp_path), "--out", str(tmp_path / "out")])
    with pytest.raises(SystemExit, match=r"bad.ipynb, cell 0: '# BEGIN SOLUTION' without"):
        exercises.main(args)
    assert not (tmp_path / "out").exists()

"""Student copies of the notebooks (minimotovla/exercises.py).

The reference for a leak is the solution notebook itself: every line between
``# BEGIN SOLUTION`` and ``# END SOLUTION`` and every line of a cell tagged
``solution`` must be absent from the student copy (unless the same line also
appears outside the solutions, where the student sees it anyway).
"""
import argparse
import ast
import re
from pathlib import Path

import nbformat
import pytest

from minimotovla import __main__ as cli
from minimotovla import exercises
from minimotovla.exercises import (
    ANSWER_PLACEHOLDER,
    STUB,
    ExerciseMarkerError,
    is_answer_cell,
    strip_solutions,
    student_copy,
    write_student_copies,
)

ROOT = Path(__file__).resolve().parents[1]
NB_DIR = ROOT / "notebooks"
NOTEBOOKS = sorted(NB_DIR.glob("*.ipynb"))
EXECUTED = ("01_flow_matching.ipynb", "04_model.ipynb")  # cheap under the smoke preset (~20 s each)
CELL_TIMEOUT_S = 300
STUB_LINE = re.compile(r"^\s*raise NotImplementedError\(['\"]Exercise: .+['\"]\)$", re.M)


def _solution_lines(cell):
    """The non-blank lines (stripped) of one cell's solutions: marked blocks, or all of an answer cell."""
    if is_answer_cell(cell):
        return [line.strip() for line in cell.source.splitlines() if line.strip()]
    lines, inside = [], False
    for line in cell.source.splitlines():
        if line.strip().startswith("# BEGIN SOLUTION"):
            inside = True
        elif line.strip() == "# END SOLUTION":
            inside = False
        elif inside and line.strip():
            lines.append(line.strip())
    return lines


def _public_lines(nb):
    """Lines (stripped) of the solution notebook that are not part of any solution."""
    solution = {line for cell in nb.cells for line in _solution_lines(cell)}
    return {line.strip() for cell in nb.cells for line in cell.source.splitlines()} - solution


def _solution_constants(nb):
    """{name: value} of every ``name = <constant>`` line inside a solution block."""
    found = {}
    for cell in nb.cells:
        for line in _solution_lines(cell) if cell.cell_type == "code" else []:
            try:
                node = ast.parse(line).body[0]
            except (SyntaxError, IndexError):
                continue
            if isinstance(node, ast.Assign) and isinstance(node.value, ast.Constant) and len(node.targets) == 1 \
                    and isinstance(node.targets[0], ast.Name):
                found[node.targets[0].id] = node.value.value
    return found


def _code(source):
    """A code cell's source without IPython magics, parsed."""
    return ast.parse("\n".join(line for line in source.splitlines() if not line.lstrip().startswith(("%", "!"))))


def _parse_cli(argv):
    parser = argparse.ArgumentParser()
    exercises.add_arguments(parser)
    return parser.parse_args(argv)


def _tiny_notebooks(folder):
    folder.mkdir(parents=True, exist_ok=True)
    nb = nbformat.v4.new_notebook(cells=[nbformat.v4.new_code_cell("# BEGIN SOLUTION\nx = 42\n# END SOLUTION")])
    nbformat.write(nb, folder / "a.ipynb")
    return folder


@pytest.fixture(scope="module")
def student(tmp_path_factory):
    """{name: (solution notebook, student copy)} built by the command into a fresh folder."""
    out = tmp_path_factory.mktemp("student")
    assert exercises.main(_parse_cli(["--out", str(out)])) == 0
    return {p.name: (nbformat.read(p, as_version=4), nbformat.read(out / p.name, as_version=4)) for p in NOTEBOOKS}


# ------------------------------------------------------------------ stubbing one cell
def test_strip_keeps_indentation_and_surroundings():
    src = "def f(x):\n    y = 1\n    # BEGIN SOLUTION\n    return x + y\n    # END SOLUTION\nprint(f)"
    out, n = strip_solutions(src)
    assert n == 1
    assert out == f"def f(x):\n    y = 1\n    {STUB}\nprint(f)"
    ast.parse(out)


def test_a_stub_raises_not_implemented_with_the_hint():
    out, _ = strip_solutions("# BEGIN SOLUTION: add 'one' to x\nx += 1\n# END SOLUTION")
    with pytest.raises(NotImplementedError, match="Exercise: add 'one' to x"):
        exec(out, {})
    with pytest.raises(NotImplementedError, match="Exercise: your turn: write your solution here"):
        exec(STUB, {})


@pytest.mark.parametrize("src, message", [
    ("# BEGIN SOLUTION\nx = 1", "without '# END SOLUTION'"),
    ("x = 1\n# END SOLUTION", "without '# BEGIN SOLUTION'"),
    ("# BEGIN SOLUTION\n# BEGIN SOLUTION\n# END SOLUTION", "inside an open block"),
])
def test_unmatched_markers_are_clear_errors(src, message):
    with pytest.raises(ExerciseMarkerError, match=message):
        strip_solutions(src, "nb.ipynb, cell 3")


def test_student_copy_clears_outputs_and_blanks_answer_cells():
    answer = nbformat.v4.new_markdown_cell("*Answer.* 42, because.", metadata={"tags": ["solution"]})
    code_answer = nbformat.v4.new_code_cell("x = 42", metadata={"tags": ["solution"]})
    nb = nbformat.v4.new_notebook(cells=[nbformat.v4.new_code_cell("# BEGIN SOLUTION\nx = 42\n# END SOLUTION"),
                                         answer, code_answer, nbformat.v4.new_markdown_cell("kept")])
    nb.cells[0].outputs = [nbformat.v4.new_output("stream", text="42")]
    nb.cells[0].execution_count = 1
    copy, n = student_copy(nb)
    assert n == 3 and copy.cells[0].outputs == [] and copy.cells[0].execution_count is None
    assert [c.source for c in copy.cells] == [STUB, ANSWER_PLACEHOLDER, STUB, "kept"]
    assert [c.id for c in copy.cells] == [c.id for c in nb.cells]
    assert nb.cells[0].source.startswith("# BEGIN") and nb.cells[1].source.startswith("*Answer.*")  # untouched


# ------------------------------------------------------------------ the committed notebooks
def test_committed_notebooks_have_marked_exercises():
    assert NOTEBOOKS, "no notebooks committed"
    blocks = {p.name: student_copy(nbformat.read(p, as_version=4), p.name)[1] for p in NOTEBOOKS}
    assert blocks["01_flow_matching.ipynb"] == 4 and blocks["04_model.ipynb"] == 4, blocks  # 01: 3 blocks, 1 answer; 04: 2 + 2


def test_student_copies_are_valid_and_line_up(student):
    for name, (original, copy) in student.items():
        nbformat.validate(copy)
        assert [c.id for c in copy.cells] == [c.id for c in original.cells], name
        for cell in copy.cells:
            if cell.cell_type == "code":
                assert cell.outputs == [] and cell.execution_count is None
                _code(cell.source)  # still Python


def test_student_copies_contain_no_solution_text(student):
    for name, (original, copy) in student.items():
        public = _public_lines(original)
        secret = {line for cell in original.cells for line in _solution_lines(cell)} - public
        shown = {line.strip() for cell in copy.cells for line in cell.source.splitlines()}
        assert not secret & shown, f"{name}: solution lines in the student copy: {sorted(secret & shown)}"
        text = "\n".join(cell.source for cell in copy.cells)
        assert "# BEGIN SOLUTION" not in text and "# END SOLUTION" not in text
        n_stubs = sum(len(STUB_LINE.findall(c.source)) for c in copy.cells if c.cell_type == "code")
        n_blocks = sum(c.source.count("# BEGIN SOLUTION") for c in original.cells if not is_answer_cell(c))
        assert n_stubs == n_blocks + sum(is_answer_cell(c) and c.cell_type == "code" for c in original.cells), name


def test_checks_do_not_reveal_a_solution_constant(student):
    """The leak of notebook 04: ``answer = "b"`` stubbed, but ``assert answer == "b"`` kept."""
    for name, (original, copy) in student.items():
        constants = _solution_constants(original)
        for cell in (c for c in copy.cells if c.cell_type == "code"):
            for node in ast.walk(_code(cell.source)):
                if not isinstance(node, ast.Compare):
                    continue
                sides = [node.left, *node.comparators]
                names = {s.id for s in sides if isinstance(s, ast.Name)}
                values = [s.value for s in sides if isinstance(s, ast.Constant)]
                leaked = [n for n in names if n in constants and constants[n] in values]
                assert not leaked, f"{name}: a check compares {leaked} with its solution value"


def test_answer_cells_are_tagged_and_blanked(student):
    """Every markdown cell that opens with *Answer* is tagged ``solution``, and blanked in the copy."""
    for name, (original, copy) in student.items():
        answers = [i for i, c in enumerate(original.cells) if c.cell_type == "markdown" and c.source.startswith("*Answer")]
        assert answers == [i for i, c in enumerate(original.cells) if is_answer_cell(c)], name
        assert all(copy.cells[i].source == ANSWER_PLACEHOLDER for i in answers), name
    assert any(is_answer_cell(c) for c in student["01_flow_matching.ipynb"][0].cells)


# ------------------------------------------------------------------ stubs fail, solutions pass
def _run(client, cell, index):
    """Execute one cell in the client's kernel; the name of the exception it raised, or None."""
    from nbclient.exceptions import CellExecutionError

    try:
        client.execute_cell(nbformat.from_dict(cell), index)
    except CellExecutionError as exc:
        return exc.ename
    return None


def _next_code_cell(nb, i):
    return next(j for j in range(i + 1, len(nb.cells)) if nb.cells[j].cell_type == "code")


@pytest.mark.parametrize("name", EXECUTED)
def test_student_checks_fail_on_the_stubs_and_pass_on_the_solutions(name, student, monkeypatch):
    """One kernel walks the notebook (smoke preset). At every stubbed cell it runs the student's
    version, then its check: one of the two must raise NotImplementedError. Then it runs the
    solution, and the walk goes on with the full notebook, whose every cell must pass."""
    from nbclient import NotebookClient

    monkeypatch.setenv("MINIMOTOVLA_SMOKE", "1")
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    monkeypatch.setenv("MPLBACKEND", "Agg")
    original, copy = student[name]
    client = NotebookClient(original, timeout=CELL_TIMEOUT_S, kernel_name="python3",
                            resources={"metadata": {"path": str(NB_DIR)}})
    stubbed = []
    with client.setup_kernel():
        for i, (full, mine) in enumerate(zip(original.cells, copy.cells)):
            if full.cell_type != "code":
                continue
            if mine.source != full.source:
                error = _run(client, mine, i)
                if error is None:                       # a stubbed function: its check cell calls it
                    j = _next_code_cell(original, i)
                    error = _run(client, original.cells[j], j)
                assert error == "NotImplementedError", f"{name}, cell {i}: the student copy's check gave {error}"
                stubbed.append(i)
            assert _run(client, full, i) is None, f"{name}, cell {i} fails in the solution notebook"
    assert len(stubbed) == sum(c.cell_type == "code" and "# BEGIN SOLUTION" in c.source for c in original.cells)


# ------------------------------------------------------------------ the command refuses to destroy data
def test_cli_refuses_to_write_into_the_notebooks_folder(tmp_path):
    src = _tiny_notebooks(tmp_path / "nbs")
    before = (src / "a.ipynb").read_text()
    for out in (src, src / "student", src / "." / "sub" / ".."):
        with pytest.raises(ValueError, match="inside the solution notebooks folder"):
            exercises.main(_parse_cli(["--notebooks", str(src), "--out", str(out), "--force"]))
    with pytest.raises(ValueError, match="inside the solution notebooks folder"):
        exercises.main(_parse_cli(["--out", str(NB_DIR), "--force"]))  # the checkout's own notebooks
    with pytest.raises(ValueError, match="inside the solution notebooks folder"):
        exercises.main(_parse_cli(["--out", str(NB_DIR / "student")]))
    assert (src / "a.ipynb").read_text() == before and sorted(p.name for p in src.iterdir()) == ["a.ipynb"]
    assert not (NB_DIR / "student").exists()


def test_cli_refuses_to_overwrite_without_force(tmp_path, capsys):
    src, out = _tiny_notebooks(tmp_path / "nbs"), tmp_path / "out"
    out.mkdir()
    (out / "a.ipynb").write_text("my work")
    with pytest.raises(ValueError, match=r"a.ipynb already exists; pass --force"):
        write_student_copies(src, out)
    assert (out / "a.ipynb").read_text() == "my work"
    assert cli.main(["exercises", "--notebooks", str(src), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and "--force" in err[0]
    assert (out / "a.ipynb").read_text() == "my work"
    assert cli.main(["exercises", "--notebooks", str(src), "--out", str(out), "--force"]) == 0
    assert STUB in nbformat.read(out / "a.ipynb", as_version=4).cells[0].source


def test_cli_refuses_an_output_path_that_is_a_file(tmp_path):
    src, out = _tiny_notebooks(tmp_path / "nbs"), tmp_path / "out"
    out.write_text("not a folder")
    with pytest.raises(ValueError, match="not a folder"):
        write_student_copies(src, out, force=True)


def test_cli_writes_atomically(tmp_path, monkeypatch):
    calls = []
    monkeypatch.setattr(exercises, "atomic_write_text", lambda path, text: calls.append(Path(path)))
    write_student_copies(_tiny_notebooks(tmp_path / "nbs"), tmp_path / "out")
    assert calls == [tmp_path / "out" / "a.ipynb"]


def test_cli_errors_on_an_unmatched_marker(tmp_path, capsys):
    bad = nbformat.v4.new_notebook(cells=[nbformat.v4.new_code_cell("# BEGIN SOLUTION\nx = 1")])
    (tmp_path / "nbs").mkdir()
    nbformat.write(bad, tmp_path / "nbs" / "bad.ipynb")
    argv = ["--notebooks", str(tmp_path / "nbs"), "--out", str(tmp_path / "out")]
    with pytest.raises(ExerciseMarkerError, match=r"bad.ipynb, cell 0: '# BEGIN SOLUTION' without"):
        exercises.main(_parse_cli(argv))
    assert cli.main(["exercises", *argv]) == 2
    assert capsys.readouterr().err.startswith("error: bad.ipynb, cell 0")
    assert not (tmp_path / "out").exists()

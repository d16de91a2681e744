"""Student copies of the notebooks: ``python -m minimotovla exercises --out DIR``.

Two kinds of solution are marked in the committed notebooks.

**Solution blocks** live inside a code cell, between two marker lines; the
``# BEGIN SOLUTION`` line may carry a hint after a colon::

    def euler_step(v, x, tau, dt):
        # BEGIN SOLUTION: one step of size dt along v
        return x + dt * v(x, tau)
        # END SOLUTION

A student copy replaces each marked block, markers included, by one line at
the indentation of the ``# BEGIN SOLUTION`` line, which raises
``NotImplementedError`` with the hint (or a generic one)::

        raise NotImplementedError('Exercise: one step of size dt along v')

**Answer cells** are whole cells (markdown discussions, typically) tagged
``solution`` in their cell metadata (``"metadata": {"tags": ["solution"]}``;
in Jupyter: View > Cell Toolbar > Tags). A student copy keeps the cell, so
the cells still line up, but replaces its text: a markdown cell by
:data:`ANSWER_PLACEHOLDER`, a code cell by the stub above.

Outputs and execution counts are cleared too (they could give answers away).
The checks after each exercise stay, so a student knows when they are done:
a check must therefore not spell out the answer (compare a hash, as notebook
04 does, or put the revealing part inside the solution block).

The command refuses to destroy data: it never writes into the folder it reads
the notebooks from (or the checkout's ``notebooks/``), and it does not
overwrite an existing file without ``--force``. Every file is written
atomically.
"""
from __future__ import annotations

import argparse
import re
from pathlib import Path

import nbformat

from .utils import atomic_write_text, check_writable_dir, repo_root

BEGIN = re.compile(r"^(\s*)# BEGIN SOLUTION(?::\s*(.*?))?\s*$")
END = re.compile(r"^\s*# END SOLUTION\s*$")
SOLUTION_TAG = "solution"  # cell metadata tag of a whole answer cell
DEFAULT_HINT = "your turn: write your solution here (see the exercise text above), then run the check"
ANSWER_PLACEHOLDER = "*Your answer.* (Write your explanation here; the solution notebook has ours.)"


class ExerciseMarkerError(ValueError):
    """A ``# BEGIN SOLUTION`` without its ``# END SOLUTION`` (or the reverse)."""


def stub(hint: str | None = None) -> str:
    """The line that replaces a solution block: ``raise NotImplementedError(<hint>)``."""
    return f"raise NotImplementedError({'Exercise: ' + (hint or DEFAULT_HINT)!r})"


STUB = stub()  # the stub of a block without a hint


def strip_solutions(source: str, where: str = "cell") -> tuple[str, int]:
    """Replace every marked block in ``source``; return (new source, number of blocks)."""
    out, indent, blocks, hint = [], None, 0, None
    for lineno, line in enumerate(source.splitlines(), 1):
        begin = BEGIN.match(line)
        if begin:
            if indent is not None:
                raise ExerciseMarkerError(f"{where}, line {lineno}: '# BEGIN SOLUTION' inside an open block")
            indent, hint, blocks = begin.group(1), begin.group(2), blocks + 1
        elif END.match(line):
            if indent is None:
                raise ExerciseMarkerError(f"{where}, line {lineno}: '# END SOLUTION' without '# BEGIN SOLUTION'")
            out.append(indent + stub(hint))
            indent = None
        elif indent is None:
            out.append(line)
    if indent is not None:
        raise ExerciseMarkerError(f"{where}: '# BEGIN SOLUTION' without '# END SOLUTION'")
    return "\n".join(out), blocks


def is_answer_cell(cell: nbformat.NotebookNode) -> bool:
    """True for a whole cell tagged ``solution``."""
    return SOLUTION_TAG in cell.get("metadata", {}).get("tags", [])


def student_copy(nb: nbformat.NotebookNode, name: str = "notebook") -> tuple[nbformat.NotebookNode, int]:
    """A copy of ``nb`` with solutions stubbed, answer cells blanked and outputs cleared.

    Returns (copy, number of solution blocks and answer cells replaced)."""
    nb, total = nbformat.from_dict(nb), 0
    for i, cell in enumerate(nb.cells):
        if is_answer_cell(cell):
            cell.source, total = (ANSWER_PLACEHOLDER if cell.cell_type == "markdown" else STUB), total + 1
            cell.pop("attachments", None)
        elif cell.cell_type == "code":
            cell.source, blocks = strip_solutions(cell.source, f"{name}, cell {i}")
            total += blocks
        if cell.cell_type == "code":
            cell.outputs, cell.execution_count = [], None
    return nb, total


def check_out_folder(src: Path, out: Path) -> None:
    """Refuse (ValueError) an output folder that is, or is inside, a solution notebooks folder."""
    check_writable_dir(out, "--out")  # a read-only mount, a name too long, a symlink loop: refused before any work
    protected = {Path(src).resolve()}
    if repo_root() is not None:
        protected.add((repo_root() / "notebooks").resolve())
    target = Path(out).resolve()
    for folder in sorted(protected):
        if target == folder or folder in target.parents:
            raise ValueError(f"--out {out} is inside the solution notebooks folder {folder}: "
                             "the student copies would overwrite the solutions; choose another folder")
    if target.exists() and not target.is_dir():
        raise ValueError(f"--out {out} exists and is not a folder")


def write_student_copies(src: Path, out: Path, force: bool = False) -> list[tuple[Path, int]]:
    """Write a student copy of every ``src/*.ipynb`` into ``out``; returns [(path, blocks)].

    Nothing is written if any notebook has a marker error, if ``out`` is a
    solution folder, or (without ``force``) if any output file exists already."""
    check_out_folder(src, out)
    notebooks = sorted(Path(src).glob("*.ipynb"))
    if not notebooks:
        raise FileNotFoundError(f"no notebooks (*.ipynb) in {src}")
    copies = [student_copy(nbformat.read(p, as_version=4), p.name) + (Path(out) / p.name,) for p in notebooks]
    existing = [str(dst) for _, _, dst in copies if dst.exists()]
    if existing and not force:
        raise ValueError(f"{', '.join(existing)} already exist{'s' if len(existing) == 1 else ''}; "
                         "pass --force to overwrite")
    for nb, _, _ in copies:
        nbformat.validate(nb)
    for nb, _, dst in copies:
        atomic_write_text(dst, nbformat.writes(nb))
    return [(dst, blocks) for _, blocks, dst in copies]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", default="student", help="folder for the student copies (default: student)")
    parser.add_argument("--notebooks", default=None, help="folder of the solution notebooks (default: the checkout's notebooks/)")
    parser.add_argument("--force", action="store_true", help="overwrite student copies that exist already")


def main(args: argparse.Namespace) -> int:
    """Write the student copies; bad input raises ValueError (one ``error:`` line, exit 2)."""
    src = Path(args.notebooks) if args.notebooks else (repo_root() or Path.cwd()) / "notebooks"
    written = write_student_copies(src, Path(args.out), force=getattr(args, "force", False))
    for path, blocks in written:
        print(f"wrote {path}  ({blocks} exercise{'s' if blocks != 1 else ''} stubbed)")
    return 0

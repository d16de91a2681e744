"""Student copies of the notebooks: ``python -m minimotovla exercises --out DIR``.

The committed notebooks keep their exercise solutions between two marker lines
inside a code cell::

    def euler_step(v, x, tau, dt):
        # BEGIN SOLUTION
        return x + dt * v(x, tau)
        # END SOLUTION

A student copy replaces each marked block, markers included, by one line at
the indentation of the ``# BEGIN SOLUTION`` line::

        raise NotImplementedError("Exercise: your turn")

Outputs and execution counts are cleared too (they could give answers away).
The asserts that check the answer stay, so a student knows when they are done.
"""
from __future__ import annotations

import argparse
import re
from pathlib import Path

import nbformat

from .utils import atomic_write_text, repo_root

BEGIN = re.compile(r"^(\s*)# BEGIN SOLUTION\s*$")
END = re.compile(r"^\s*# END SOLUTION\s*$")
STUB = 'raise NotImplementedError("Exercise: your turn")'


class ExerciseMarkerError(ValueError):
    """A ``# BEGIN SOLUTION`` without its ``# END SOLUTION`` (or the reverse)."""


def strip_solutions(source: str, where: str = "cell") -> tuple[str, int]:
    """Replace every marked block in ``source``; return (new source, number of blocks)."""
    out, indent, blocks = [], None, 0
    for lineno, line in enumerate(source.splitlines(), 1):
        begin = BEGIN.match(line)
        if begin:
            if indent is not None:
                raise ExerciseMarkerError(f"{where}, line {lineno}: '# BEGIN SOLUTION' inside an open block")
            indent, blocks = begin.group(1), blocks + 1
        elif END.match(line):
            if indent is None:
                raise ExerciseMarkerError(f"{where}, line {lineno}: '# END SOLUTION' without '# BEGIN SOLUTION'")
            out.append(indent + STUB)
            indent = None
        elif indent is None:
            out.append(line)
    if indent is not None:
        raise ExerciseMarkerError(f"{where}: '# BEGIN SOLUTION' without '# END SOLUTION'")
    return "\n".join(out), blocks


def student_copy(nb: nbformat.NotebookNode, name: str = "notebook") -> tuple[nbformat.NotebookNode, int]:
    """A copy of ``nb`` with solutions stubbed and outputs cleared; returns (copy, blocks)."""
    nb, total = nbformat.from_dict(nb), 0
    for i, cell in enumerate(nb.cells):
        if cell.cell_type != "code":
            continue
        cell.source, blocks = strip_solutions(cell.source, f"{name}, cell {i}")
        cell.outputs, cell.execution_count, total = [], None, total + blocks
    return nb, total


def write_student_copies(src: Path, out: Path) -> list[tuple[Path, int]]:
    """Write a student copy of every ``src/*.ipynb`` into ``out``; returns [(path, blocks)]."""
    notebooks = sorted(Path(src).glob("*.ipynb"))
    if not notebooks:
        raise FileNotFoundError(f"no notebooks (*.ipynb) in {src}")
    copies = [student_copy(nbformat.read(p, as_version=4), p.name) + (p,) for p in notebooks]  # check all first
    written = []
    for nb, blocks, p in copies:
        nbformat.validate(nb)
        atomic_write_text(Path(out) / p.name, nbformat.writes(nb))
        written.append((Path(out) / p.name, blocks))
    return written


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", default="student", help="folder for the student copies (default: student)")
    parser.add_argument("--notebooks", default=None, help="folder of the solution notebooks (default: the checkout's notebooks/)")


def main(args: argparse.Namespace) -> int:
    src = Path(args.notebooks) if args.notebooks else (repo_root() or Path.cwd()) / "notebooks"
    try:
        written = write_student_copies(src, Path(args.out))
    except (ExerciseMarkerError, FileNotFoundError) as exc:
        raise SystemExit(f"error: {exc}") from exc
    for path, blocks in written:
        print(f"wrote {path}  ({blocks} exercise{'s' if blocks != 1 else ''} stubbed)")
    return 0

"""The command line: ``python -m minimotovla COMMAND [options]``.

Each command lives in its own module, which provides two functions:
``add_arguments(parser)`` and ``main(args) -> int``. A module is imported
only when its command runs, so ``--help`` is instant.

Bad input gets one behaviour, here and only here: a usage error of argparse,
or a ValueError (``utils.BadInput`` and every project error type subclass it),
KeyError, FileNotFoundError or a permission / not-a-folder error raised by a
command, is printed as one ``error: ...`` line on stderr with exit status 2.
"""
from __future__ import annotations

import argparse
import importlib
import os
import sys

from .utils import cut

DEBUG_ENV = "MINIMOTOVLA_DEBUG"  # set to 1 to see the full traceback of a bad-input error

# command -> (module, one-line help)
COMMANDS = {
    "demo": ("minimotovla.demo", "run the project's main job and say where its outputs went"),
    "generate": ("minimotovla.sim.generate", "generate the labeled robot, unlabeled robot and human datasets"),
    "lift": ("minimotovla.lifting.cli", "turn episodes into dynamic point clouds"),
    "data-report": ("minimotovla.data_report", "how many stage-1/2 samples the datasets give, valid point-steps, hand share"),
    "export": ("minimotovla.datasets.export", "write a dataset in LeRobot's dataset format (LeRobotDataset v3.0)"),
    "fingerprint": ("minimotovla.datasets.fingerprint", "content hashes of the datasets and lifted clouds, to compare machines"),
    "view": ("minimotovla.viewer.server", "open an episode / lifted dataset / result folder in the 3D viewer"),
    "train": ("minimotovla.train.cli", "train a stage (0: VLM pretraining, 1: dynamics, 2: actions)"),
    "evaluate": ("minimotovla.evaluate.cli", "closed-loop rollouts of a policy (expert, random, checkpoint): success per task"),
    "noise-sweep": ("minimotovla.evaluate.noise", "how precise must perception be: a privileged policy with a position error"),
    "experiment": ("minimotovla.evaluate.experiment", "train and evaluate every variant over seeds; the results table"),
    "offline": ("minimotovla.train.offline", "checks before rollouts: stage-1 cloud error vs baselines, stage-2 action error"),
    "floor": ("minimotovla.evaluate.floor", "is a video-only task a transfer test? expert, hand, random, pi0 (B), privileged"),
    "transfer": ("minimotovla.evaluate.transfer", "stage 1 on motions seen only by another embodiment (hand vs gripper)"),
    "ship": ("minimotovla.train.shipped", "pack a trained transfer-preset policy into data/ (with its recorded check)"),
    "vlm-report": ("minimotovla.train.vlm_report", "held-out table of a stage-0 VLM beside the blind baseline, and a probe"),
    "bench": ("minimotovla.bench", "speed figures: parameters, sampling latency, throughput"),
    "exercises": ("minimotovla.exercises", "write student copies of the notebooks (solutions stubbed)"),
    "report": ("minimotovla.evaluate.results_page", "write the results page (docs/results.md) from the committed result files"),
}


def _load(module_name: str):
    try:
        return importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        if exc.name == module_name:
            raise SystemExit(f"error: {module_name} is not part of this version yet") from exc
        raise


MAX_ERROR = 600  # characters of an error line: a longer one (a 100 KB --tasks value) is cut in the middle
BAD_INPUT = (ValueError, KeyError, FileNotFoundError, PermissionError, IsADirectoryError, NotADirectoryError,
             FileExistsError)


class Parser(argparse.ArgumentParser):
    """argparse whose usage errors are one ``error:`` line and exit 2, like every other bad input."""

    def error(self, message: str):
        self.exit(2, f"error: {self.prog}: {cut(' '.join(message.split()), MAX_ERROR)}  (see --help)\n")


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The parser; only ``command``'s module is imported to add its options."""
    parser = Parser(prog="python -m minimotovla",
                                     description="minimotovla: MotoVLA, small and readable.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module_name, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.set_defaults(_module=module_name)
        if name == command:
            _load(module_name).add_arguments(p)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run one command; Ctrl-C ends it with one ``interrupted: ...`` line and status 130 (``interrupts.py``)."""
    try:
        return _main(argv)
    except KeyboardInterrupt as exc:
        from .interrupts import EXIT_STATUS, interrupted_line

        print(interrupted_line(exc), file=sys.stderr)
        return EXIT_STATUS


def _main(argv: list[str] | None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    command = argv[0] if argv and argv[0] in COMMANDS else None
    parser = build_parser(command)
    args = parser.parse_args(argv)
    if not args.command:
        parser.print_help()
        print(f"error: no COMMAND given; one of {', '.join(COMMANDS)}", file=sys.stderr)
        return 2
    try:
        return int(_load(args._module).main(args) or 0)
    except BAD_INPUT as exc:  # bad input: one clear line, no traceback
        if os.environ.get(DEBUG_ENV):
            raise
        message = exc.args[0] if isinstance(exc, KeyError) and exc.args else exc
        message = cut(" ".join(str(message).split()), MAX_ERROR)  # one line, whatever the message held
        print(f"error: {message}  (set {DEBUG_ENV}=1 for the traceback)", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())

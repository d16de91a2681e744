"""Made-up run folders of the transfer experiment (summary.json + episodes.csv per row and seed), for the tests of
its report (``test_evaluate.py``) and of the results page (``test_results_page.py``)."""
import json
from pathlib import Path

from minimotovla.sim import TASKS

CELL = {"success": 0.5, "se": 0.1, "n": 2, "reached": 1.0, "touched": 1.0, "grasped": 0.5, "moved_right": 0.5,
        "moved_wrong": 0.0}


def fake_transfer_runs(out: Path, cfg) -> None:
    """Every row of ``cfg`` on two scenes per task: MotoVLA (R + H) slides the cube in both, every row succeeds on
    the first scene of every other task and fails the second."""
    for row in cfg.variants:
        for seed in cfg.seeds:
            folder = out / "runs" / row / f"seed{seed}_boxes"
            folder.mkdir(parents=True)
            summary = {"row": row, "seed": seed, "tasks": {t: dict(CELL) for t in TASKS},
                       "means": {"in_domain": CELL, "out_of_domain": CELL}, "labeled_per_task": 45}
            (folder / "summary.json").write_text(json.dumps(summary))
            good = row == "motovla-rh"
            lines = ["task,seed,success"] + [f"{t},{k},{good and t == 'slide_red_cube_away' or k == 0}"
                                             for t in TASKS for k in range(2)]
            (folder / "episodes.csv").write_text("\n".join(lines) + "\n")

"""The two stills of the method at work at the top of the README: a trained policy succeeding, and stage 1's guess.

    MUJOCO_GL=egl .venv/bin/python scripts/readme_stills.py [--out docs/images] [--stage1 PATH]

``rollout.png`` (1400 x 390 px): the shipped MotoVLA (R + H) policy (``data/policy_transfer_motovla-rh.pt``,
``data/README.md``) on the first validation scene of ``red_cube_on_plate`` that its recorded check counts as a
success, rolled out again (``evaluate.rollout_episode``: an episode is a function of the policy, task and scene)
and drawn as the evaluation videos are (``evaluate/video.py``: the yellow dots are the chunk in force, the green
ring the pinch point, the instruction along the bottom): five frames from the start to the success.

``stage1_view.png`` (1100 x 640 px): the stage-1 prediction page (``viewer/stage1.py``) of the run ``--stage1``
(default: the classroom preset's MotoVLA (R + H) run that ``make demo`` and notebook 05 train,
``outputs/checkpoints/classroom/motovla-rh/seed0/stage1.pt``; the committed picture: notebook 05's, 1000 steps) on a
validation robot video, at its middle prediction: the lifted cloud (grey), the true future (green) and the
predicted one (blue, lighter for later steps), taken by headless Chromium (``viewer/screenshot.py``).

Runtime: about 2 min on two shared cores (the rollout 10 s; loading the stage-1 videos 30-60 s; the software
WebGL screenshot 20-40 s).
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402

TASK = "red_cube_on_plate"
SHOWN = 5  # frames of the rollout strip


def draw_rollout(path: Path) -> Path:
    """A strip of :data:`SHOWN` drawn frames of the shipped MotoVLA (R + H) succeeding on a validation scene."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from minimotovla.evaluate import rollout_episode
    from minimotovla.evaluate.files import predicted_poses
    from minimotovla.evaluate.video import video_frames
    from minimotovla.train.runs import load_run
    from minimotovla.train.shipped import load_shipped, shipped_policy_path

    check = load_run(shipped_policy_path("motovla-rh"))["shipped"]["check"]["outcomes"]
    seed = next(o["seed"] for o in check if o["task"] == TASK and o["success"])
    res = rollout_episode(load_shipped("motovla-rh"), TASK, seed, record=True)
    if not res.success:
        raise RuntimeError(f"the shipped policy no longer succeeds on {TASK}, scene {seed}")
    frames = list(video_frames(res.episode, predicted_poses(res), res.chunk_steps, res.reason))
    show = np.linspace(0, len(frames) - 1, SHOWN).round().astype(int)
    fig, axes = plt.subplots(1, SHOWN, figsize=(14, 3.9), dpi=100)
    for ax, t in zip(axes, show):
        ax.imshow(frames[t][..., ::-1], interpolation="lanczos")
        ax.set_title(f"t = {t / 5:.1f} s", fontsize=10, pad=3)
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle(f"the shipped MotoVLA (R + H) policy, validation scene {seed:,}: success after {res.steps} steps "
                 "(yellow: the chunk it predicted)", fontsize=11)
    fig.subplots_adjust(left=0.004, right=0.996, bottom=0.01, top=0.84, wspace=0.02)
    _save(fig, path)
    plt.close(fig)
    return path


def draw_stage1(stage1: Path, path: Path) -> Path:
    """The stage-1 prediction page on a validation robot video, at its middle prediction, as a PNG."""
    import tempfile

    from minimotovla.viewer.export import save_html
    from minimotovla.viewer.screenshot import screenshot
    from minimotovla.viewer.stage1 import stage1_view

    rec, s = stage1_view(stage1, "unlabeled")
    f = s["frames"][len(s["frames"]) // 2]
    with tempfile.TemporaryDirectory() as tmp:
        html = save_html(rec.frames(f, f + 1), Path(tmp) / "still.html")
        screenshot(html, path, size=(1100, 640), timeout=300, settle=5.0)
    print(f"stage 1 on {s['episode']} at frame {f}: predicted {s['predicted_mm']:.1f} mm, "
          f"'nothing moves' {s['nothing_moves_mm']:.1f} mm")
    return path


def _save(fig, path: Path) -> None:
    import io

    from PIL import Image

    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.open(buf).convert("RGB").save(path, optimize=True)


def main(argv=None) -> int:
    from minimotovla.utils import outputs_root

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", default="docs/images", help="folder of rollout.png and stage1_view.png")
    p.add_argument("--stage1", default=None, help="the stage-1 run to show (default: the classroom preset's MotoVLA (R + H) run)")
    args = p.parse_args(argv)
    out = Path(args.out)
    stage1 = Path(args.stage1) if args.stage1 else outputs_root() / "checkpoints/classroom/motovla-rh/seed0/stage1.pt"
    if out.exists() and not out.is_dir():
        print(f"error: --out {out} is not a folder", file=sys.stderr)
        return 2
    if not stage1.is_file():
        print(f"error: no stage-1 run {stage1} (make demo trains it)", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    for png in (draw_rollout(out / "rollout.png"), draw_stage1(stage1, out / "stage1_view.png")):
        print(f"wrote {png} ({png.stat().st_size / 1e3:.0f} kB)")
    print(f"done in {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

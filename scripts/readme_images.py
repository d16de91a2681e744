"""The two pictures at the top of the README: the toy world and the 3D viewer.

    MUJOCO_GL=egl .venv/bin/python scripts/readme_images.py [--out docs/images]

``world.png`` (1400 x 325 px): the WidowX world from the dataset camera, one
row of frames of the three kinds of training data, each group titled with its
kind and instruction: a labeled robot demo ("put the red cube on the plate")
at its start, when the cube is 10 cm up and at its end; a human-hand video
("push the button") when the cap is lowest; an unlabeled robot video ("knock
over the can") when the gripper first tilts the can and when the can is down.
The frames are found from the recorded body poses (``world_panels``). Each
episode is recorded by the dataset generator's own function
(``minimotovla.sim.generate.run_episode``: ``build_world``, the task's
demonstrator ``RobotExpert`` / ``HumanDemonstrator``, ``record_episode``) on
seeds no dataset or evaluation uses (``SEEDS``), rendered at ``IMAGE_SIZE``
instead of the datasets' 160 x 160.

``viewer.png`` (1400 x 800 px): the live 3D viewer
(``minimotovla.viewer.ViewerServer``, bound to 127.0.0.1) on the labeled
episode above, lifted by ``minimotovla.lifting.pipeline.lift_episode`` with
the classroom preset's settings (rendered mask and depth, 200 points at each
of 4 query frames), at the frame where the cube is carried over the plate: the
lifted dynamic point cloud of the gripper (magenta) with its trail back to the
first frame (white-pink: down to the cube, up, across), the posed arm and
objects, and the dataset camera as a frustum showing its image. The browser
camera is ``ViewerShot``; headless Chromium takes the screenshot
(``minimotovla.viewer.screenshot``; ``make browser`` installs it).

Runtime: about 50 s on two shared CPU cores (three episodes, 7 s; lifting,
2 s; the software-WebGL screenshot, 20-40 s). Seeds are fixed, so a rerun draws
the same scenes (PNG bytes may differ between library versions).
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402

IMAGE_SIZE = (256, 256)  # (H, W) of the rendered frames (the datasets use 160 x 160)
MAX_STEPS = 60  # control steps before an episode is cut, as in the datasets (sim.generate.GenConfig)
# datasets use seeds below 300 000 (sim.generate.SEED_BASE), evaluation 1 000 000 and up (sim.EVAL_SEED_START)
SEEDS = {"labeled": 500_000, "human": 500_000, "unlabeled": 500_000}


@dataclass(frozen=True)
class Panel:
    """One frame of the world picture."""

    dataset: str  # which episode: "labeled", "human" or "unlabeled"
    t: int  # frame index (5 Hz)
    moment: str  # what happens at t


KIND = {"labeled": "labeled robot demo (video + actions)", "human": "human video (no actions)",
        "unlabeled": "unlabeled robot video (no actions)"}


def record(dataset: str, task: str):
    """The Episode of ``task`` for ``dataset`` on its seed in ``SEEDS``, at ``IMAGE_SIZE``."""
    from minimotovla.sim.generate import run_episode

    ep = run_episode(dataset, task, SEEDS[dataset], IMAGE_SIZE, MAX_STEPS)
    if not ep.success:
        raise RuntimeError(f"{dataset} {task} (seed {SEEDS[dataset]}) failed; pick another seed in SEEDS")
    return ep


def _tilt(quat: np.ndarray) -> np.ndarray:
    """(T,) angle (rad) between a body's z axis and the vertical, from its (T, 4) wxyz quaternions."""
    x, y = quat[:, 1], quat[:, 2]
    return np.arccos(np.clip(1 - 2 * (x * x + y * y), -1.0, 1.0))


def _first(flags: np.ndarray) -> int:
    """Index of the first True (the moment a condition starts to hold)."""
    if not flags.any():
        raise RuntimeError("readme_images: the episode never reaches the moment to show; pick another seed")
    return int(np.argmax(flags))


def world_panels(eps: dict) -> list[Panel]:
    """The frames to show, found from the recorded body poses (not fixed indices)."""
    lab, hum, unl = eps["labeled"], eps["human"], eps["unlabeled"]
    cube = lab.body_pos[:, lab.body_names.index("red_cube"), 2]
    lifted = _first(cube > cube[0] + 0.10)  # the cube 10 cm above where it lay
    pressed = int(np.argmin(hum.body_pos[:, hum.body_names.index("button_cap"), 2]))  # the cap at its lowest
    tilt = np.degrees(_tilt(unl.body_quat[:, unl.body_names.index("can")]))
    touched, fallen = _first(tilt > 5), _first(tilt > 75)

    def at(ep, t):
        return f"t = {t / ep.fps:.1f} s"

    return [Panel("labeled", 0, f"{at(lab, 0)}: start"), Panel("labeled", lifted, f"{at(lab, lifted)}: lifted"),
            Panel("labeled", lab.T - 1, f"{at(lab, lab.T - 1)}: placed"),
            Panel("human", pressed, f"{at(hum, pressed)}: pressed"),
            Panel("unlabeled", touched, f"{at(unl, touched)}: pushed"),
            Panel("unlabeled", fallen, f"{at(unl, fallen)}: knocked over")]


def draw_world(eps: dict, path: Path) -> Path:
    """One row of frames, grouped by episode; a group is titled with its kind of data and instruction."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = world_panels(eps)
    groups = list(dict.fromkeys(p.dataset for p in panels))  # in order of appearance
    # one column per panel, a narrow empty column between groups
    cols, ratios = [], []
    for g in groups:
        if cols:
            cols.append(None)
            ratios.append(0.06)
        cols += [p for p in panels if p.dataset == g]
        ratios += [1.0] * sum(p.dataset == g for p in panels)
    fig = plt.figure(figsize=(14, 3.25), dpi=100)
    grid = fig.add_gridspec(1, len(cols), width_ratios=ratios, left=0.004, right=0.996, bottom=0.01, top=0.755,
                            wspace=0.025)
    spans: dict = {}
    for i, p in enumerate(cols):
        if p is None:
            continue
        ax = fig.add_subplot(grid[0, i])
        ax.imshow(eps[p.dataset].rgb[p.t], interpolation="lanczos")
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_title(p.moment, fontsize=10, pad=3)
        box = ax.get_position()
        lo, hi = spans.get(p.dataset, (box.x0, box.x1))
        spans[p.dataset] = (min(lo, box.x0), max(hi, box.x1))
    for g, (lo, hi) in spans.items():
        fig.text((lo + hi) / 2, 0.975, KIND[g], ha="center", va="top", fontsize=11, weight="bold")
        fig.text((lo + hi) / 2, 0.885, f"\"{eps[g].instruction}\"", ha="center", va="top", fontsize=10.5,
                 style="italic")
    path.parent.mkdir(parents=True, exist_ok=True)
    save_png(fig, path)
    plt.close(fig)
    return path


def save_png(fig, path: Path) -> None:
    """Save ``fig`` as an RGB PNG, recompressed by Pillow (``optimize``: about 12 % fewer bytes than
    matplotlib's; a 256-colour palette would halve them again but bands the wall's gradient)."""
    import io

    from PIL import Image

    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    Image.open(buf).convert("RGB").save(path, optimize=True)


@dataclass(frozen=True)
class ViewerShot:
    """How the viewer picture is taken (world frame: x towards the dataset camera, z up, metres)."""

    size: tuple = (1400, 800)  # (W, H) of the screenshot in pixels
    eye: tuple = (1.15, -0.35, 0.80)  # browser camera position: in front of the table, left of the dataset camera
    look_at: tuple = (0.12, 0.24, 0.19)  # right of the objects, so that the scene clears the viewer's panel
    fov: float = 30.0  # vertical field of view (degrees)
    timeout: float = 300.0  # s to wait for software WebGL to draw the scene


def viewer_frame(ep) -> int:
    """The frame shown: the cube carried over the plate (within 1 cm in xy), before it is lowered."""
    cube = ep.body_pos[:, ep.body_names.index("red_cube"), :2]
    plate = ep.body_pos[0, ep.body_names.index("plate"), :2]
    return _first(np.linalg.norm(cube - plate, axis=1) < 0.01)


def draw_viewer(ep, path: Path, shot: ViewerShot = ViewerShot()) -> Path:
    """Screenshot of the live viewer on ``ep`` and its lifted cloud, at :func:`viewer_frame`."""
    from minimotovla.lifting.config import preset_config
    from minimotovla.lifting.pipeline import lift_episode
    from minimotovla.viewer import Recording, ViewerServer
    from minimotovla.viewer.screenshot import screenshot

    t = viewer_frame(ep)
    rec = Recording.from_episode(ep, title=f"{ep.task} (seed {ep.seed}, labeled robot demo)")
    rec.add_pointcloud(lift_episode(ep, preset_config("classroom"), name=ep.task))
    rec.layers["lifted metric"].trail = t  # the points' whole path up to t (the viewer's default: 6 frames)
    path.parent.mkdir(parents=True, exist_ok=True)
    with ViewerServer(rec, host="127.0.0.1", port=0, play=False) as viewer:
        viewer._frame.value = t  # the timeline slider (ViewerServer has no public set_frame)
        cam = viewer.server.initial_camera  # what a browser opening the page starts with
        cam.position, cam.look_at, cam.up, cam.fov = shot.eye, shot.look_at, (0.0, 0.0, 1.0), np.radians(shot.fov)
        screenshot(viewer.url, path, size=shot.size, timeout=shot.timeout, poll=2.0, settle=5.0)
    return path


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", default="docs/images", help="folder of world.png and viewer.png (default docs/images)")
    args = p.parse_args(argv)
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        print(f"error: --out {out} is not a folder", file=sys.stderr)
        return 2
    from minimotovla.viewer.screenshot import find_browser

    if find_browser() is None:
        print("error: no Chromium on PATH for the viewer screenshot (install it: make browser)", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    eps = {"labeled": record("labeled", "red_cube_on_plate"), "human": record("human", "push_button"),
           "unlabeled": record("unlabeled", "knock_over_can")}
    print(f"recorded 3 episodes in {time.perf_counter() - t0:.0f} s")
    for png in [draw_world(eps, out / "world.png"), draw_viewer(eps["labeled"], out / "viewer.png")]:
        print(f"wrote {png} ({png.stat().st_size / 1e3:.0f} kB)")
    print(f"done in {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

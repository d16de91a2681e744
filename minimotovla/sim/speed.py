"""Speed of the world: ``python -m minimotovla.sim.speed [--sizes 96,160,224]``.

Prints rendering frames per second (RGB + depth + segmentation, i.e. one
``world.render()``), physics-only control steps per second, and recorded
robot episodes per second (physics + IK + rendering, no saving), per image
size. Figures depend on the machine and its load; report them with the
command line and the machine.
"""
from __future__ import annotations

import argparse
import time

import numpy as np


def render_fps(image_size=(160, 160), frames: int = 100, embodiment: str = "robot") -> float:
    """Frames per second of ``world.render()`` (RGB + depth + segmentation)."""
    from .world import build_world

    world = build_world(0, "red_cube_on_plate", embodiment=embodiment, image_size=image_size)
    world.render()  # the first call creates the GL context
    t0 = time.perf_counter()
    for _ in range(frames):
        world.render()
    return frames / (time.perf_counter() - t0)


def control_steps_per_second(steps: int = 50) -> float:
    """5 Hz control steps per second (IK + 1/5 s of physics), no rendering."""
    from .world import build_world

    world = build_world(0, "red_cube_on_plate", image_size=(16, 16))
    rng = np.random.default_rng(0)
    t0 = time.perf_counter()
    for _ in range(steps):
        world.step(np.concatenate([rng.uniform(-0.01, 0.01, 3), [0, 0, 0], [rng.random()]]))
    return steps / (time.perf_counter() - t0)


def episodes_per_second(image_size=(160, 160), episodes: int = 3) -> tuple[float, float]:
    """(episodes/s, frames/s) of recording expert episodes of red_cube_on_plate (no saving)."""
    from .expert import RobotExpert
    from .record import record_episode
    from .tasks import get_task
    from .world import build_world

    frames, t0 = 0, time.perf_counter()
    for seed in range(episodes):
        world = build_world(seed, "red_cube_on_plate", image_size=image_size)
        frames += record_episode(world, RobotExpert(world, get_task("red_cube_on_plate"),
                                                    np.random.default_rng(seed)), 60).T
    seconds = time.perf_counter() - t0
    return episodes / seconds, frames / seconds


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m minimotovla.sim.speed", description=__doc__.splitlines()[0])
    p.add_argument("--sizes", default="96,160,224", help="square image sides to time")
    p.add_argument("--frames", type=int, default=200, help="frames rendered per size")
    p.add_argument("--episodes", type=int, default=3, help="episodes recorded per size")
    args = p.parse_args(argv)
    print(f"control steps (IK + physics): {control_steps_per_second():6.1f} /s")
    for side in (int(s) for s in args.sizes.split(",")):
        fps = render_fps((side, side), args.frames)
        eps, efps = episodes_per_second((side, side), args.episodes)
        print(f"{side}x{side}: render {fps:6.1f} frames/s;  recording {eps:5.2f} episodes/s ({efps:5.1f} frames/s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""The MuJoCo world: WidowX arm, table-top scene, tasks, IK, experts, recording.

    from minimotovla.sim import build_world, TASKS, get_task
    world = build_world(seed=0, task="red_cube_on_plate")   # or embodiment="human"

Files: ``arm.py`` (the WidowX 250 S), ``scene.py`` (table, objects, camera),
``textures.py``, ``world.py`` (build_world / World: render, project, step),
``ik.py`` (damped least squares, actions), ``tasks.py`` (the task table and
success checks), ``expert.py`` (scripted robot expert), ``hand.py`` /
``human.py`` (the human hand and its demonstrator), ``record.py`` (episodes),
``generate.py`` (the three datasets; ``python -m minimotovla generate``).

Seeds: dataset episodes use seeds below ``EVAL_SEED_START``; evaluation
rollouts use seeds from it upwards, so the two never share a scene.
"""
import os

os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering; must precede `import mujoco`

from .tasks import TASKS, Task, get_task, tasks_for
from .world import World, build_world, close_renderers

EVAL_SEED_START = 1_000_000  # evaluation seeds are >= this; dataset seeds are below it

__all__ = ["TASKS", "Task", "get_task", "tasks_for", "World", "build_world", "close_renderers",
           "EVAL_SEED_START"]

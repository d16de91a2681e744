"""Lifting: from a video to a dynamic point cloud (the input of stage 1).

- ``pipeline.py``  video -> dynamic point cloud: query frame, mask, sample, track, lift (no ground truth)
- ``metrics.py``   the simulator's ground truth and the error of every step
- ``cli.py``       ``python -m minimotovla lift``: whole datasets, cached, with a report

    from minimotovla.lifting import LiftConfig, lift_episode
    pc = lift_episode(load_episode(path), LiftConfig(n_points=200))
"""
from .pipeline import LiftConfig, LiftingError, lift_episode

__all__ = ["LiftConfig", "LiftingError", "lift_episode"]

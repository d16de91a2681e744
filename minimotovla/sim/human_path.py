"""The path a human hand follows: minimum-jerk moves between waypoints, plus tremor.

People move their hand along nearly straight paths with a bell-shaped speed
profile that minimises jerk (Flash & Hogan, 1985). Between two waypoints
p0 -> p1 taking T seconds, with s = t / T in [0, 1]:

    x(s) = p0 + (p1 - p0) (10 s^3 - 15 s^4 + 6 s^5)                   (min_jerk)

Orientations are interpolated by slerp along the same s-profile; a smooth
tremor (a few random low-frequency sinusoids) is added to both. The planner
that places the waypoints for a task is ``human.py``.
"""
from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np


def min_jerk(p0, p1, s):
    """Minimum-jerk interpolation x(s) = p0 + (p1 - p0)(10 s^3 - 15 s^4 + 6 s^5), s in [0, 1].

    ``p0``, ``p1``: arrays of one shape (or scalars); ``s``: a scalar. Returns
    an array of that shape.
    """
    s = float(s)
    if not np.isfinite(s) or not 0.0 <= s <= 1.0:
        raise ValueError(f"min_jerk: s must be a number in [0, 1], got {s!r}")
    p0, p1 = np.asarray(p0, dtype=float), np.asarray(p1, dtype=float)
    if p0.shape != p1.shape:
        raise ValueError(f"min_jerk: p0 and p1 must have one shape, got {p0.shape} and {p1.shape}")
    return p0 + (p1 - p0) * (10 * s**3 - 15 * s**4 + 6 * s**5)


# ------------------------------------------------------------------ rotations
def quat_ypr(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """Hand orientation R = Rz(yaw) Ry(pitch) Rx(roll) as a (w, x, y, z) quaternion.

    With the hand frame of ``hand.py``, yaw is the heading of the fingers and a
    positive pitch tips the fingertips down.
    """
    out = np.zeros(4)
    mujoco.mju_euler2Quat(out, np.array([yaw, pitch, roll], dtype=float), "zyx")  # intrinsic z, y', x''
    return out


def slerp(q0: np.ndarray, q1: np.ndarray, s: float) -> np.ndarray:
    """Spherical linear interpolation of unit quaternions, s in [0, 1] (shortest way)."""
    q0, q1 = np.asarray(q0, float), np.asarray(q1, float)
    dot = float(q0 @ q1)
    if dot < 0:
        q1, dot = -q1, -dot
    if dot > 0.9995:
        q = q0 + s * (q1 - q0)
        return q / np.linalg.norm(q)
    theta = np.arccos(dot)
    return (np.sin((1 - s) * theta) * q0 + np.sin(s * theta) * q1) / np.sin(theta)


def rotate(quat: np.ndarray, v) -> np.ndarray:
    out = np.zeros(3)
    mujoco.mju_rotVecQuat(out, np.asarray(v, float), np.asarray(quat, float))
    return out


def _quat_rotvec(v: np.ndarray) -> np.ndarray:
    """Quaternion of the rotation vector ``v`` (axis * angle)."""
    angle = float(np.linalg.norm(v))
    if angle < 1e-12:
        return np.array([1.0, 0, 0, 0])
    return np.concatenate([[np.cos(angle / 2)], np.sin(angle / 2) * np.asarray(v) / angle])


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    out = np.zeros(4)
    mujoco.mju_mulQuat(out, np.asarray(a, float), np.asarray(b, float))
    return out


# ------------------------------------------------------------------ the path
@dataclass
class Waypoint:
    """Where the hand should be when a move ends."""

    pos: np.ndarray       # (3,) palm (mocap) position, world
    quat: np.ndarray      # (4,) palm orientation (w, x, y, z)
    curl: np.ndarray      # (5,) finger closure in [0, 1] (index, middle, ring, little, thumb)
    duration: float       # seconds the move to here takes (0 for the first waypoint)
    event: str = ""       # "grasp" or "release", fired once the waypoint is reached
    still: bool = False   # the palm does not move (fingers only): its timing is fixed


class Tremor:
    """Smooth jitter: a sum of three random sinusoids per axis, amplitude ``amp``."""

    def __init__(self, rng: np.random.Generator, amp: float, band: tuple, dim: int = 3):
        self.freq = rng.uniform(*band, size=(3, dim))           # (3, dim) Hz
        self.phase = rng.uniform(0, 2 * np.pi, size=(3, dim))
        self.amp = amp * rng.uniform(0.5, 1.0, size=(3, dim)) / np.sqrt(3)

    def __call__(self, t: float) -> np.ndarray:
        return (self.amp * np.sin(2 * np.pi * self.freq * t + self.phase)).sum(0)  # (dim,)


class HumanPath:
    """Min-jerk moves through waypoints, plus tremor: the hand's pose at any time."""

    def __init__(self, waypoints: list[Waypoint], tremor_pos: Tremor, tremor_rot: Tremor):
        self.waypoints = waypoints
        self.t_end = np.cumsum([w.duration for w in waypoints])  # arrival time at each waypoint
        self.tremor_pos, self.tremor_rot = tremor_pos, tremor_rot

    @property
    def duration(self) -> float:
        return float(self.t_end[-1])

    def events(self) -> list[tuple[float, str]]:
        """(time, event) of every waypoint that has one."""
        return [(float(t), w.event) for t, w in zip(self.t_end, self.waypoints) if w.event]

    def pose(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(pos (3,), quat (4,), curl (5,)) of the hand at time ``t`` seconds."""
        t = float(np.clip(t, 0.0, self.duration))
        i = int(np.searchsorted(self.t_end, t, side="left"))
        a, b = self.waypoints[max(i - 1, 0)], self.waypoints[i]
        s = 1.0 if b.duration <= 0 else (t - (self.t_end[i] - b.duration)) / b.duration
        s = float(np.clip(s, 0.0, 1.0))
        pos = min_jerk(a.pos, b.pos, s) + self.tremor_pos(t)
        quat = slerp(a.quat, b.quat, float(min_jerk(0.0, 1.0, s)))
        quat = quat_mul(_quat_rotvec(self.tremor_rot(t)), quat)
        return pos, quat, np.clip(min_jerk(a.curl, b.curl, s), 0.0, 1.0)


class PathBuilder:
    """Appends waypoints, timing each move from its length and the person's pace
    (``cfg``: a ``human.HumanConfig``)."""

    def __init__(self, rng: np.random.Generator, cfg, pace: float, start: Waypoint):
        self.rng, self.cfg, self.pace = rng, cfg, pace
        self.waypoints = [start]

    @property
    def last(self) -> Waypoint:
        return self.waypoints[-1]

    def move(self, pos, quat, curl=None, event: str = "", slow: float = 1.0) -> None:
        """Move the palm to ``pos``/``quat`` (fingers to ``curl``) in one min-jerk segment."""
        turn = 2 * np.arccos(min(1.0, abs(float(np.dot(quat, self.last.quat)))))
        length = np.linalg.norm(np.subtract(pos, self.last.pos)) + 0.05 * turn  # 1 rad ~ 5 cm
        T = max(self.cfg.min_move, length / (self.cfg.mean_speed * self.pace)) * slow
        T *= 1 + self.rng.uniform(-self.cfg.segment_spread, self.cfg.segment_spread)
        curl = self.last.curl if curl is None else np.asarray(curl, float)
        self.waypoints.append(Waypoint(np.asarray(pos, float), np.asarray(quat, float), curl, T, event))

    def still(self, seconds: float, curl=None, event: str = "") -> None:
        """Keep the palm where it is for ``seconds`` (fingers moving to ``curl``)."""
        curl = self.last.curl if curl is None else np.asarray(curl, float)
        self.waypoints.append(Waypoint(self.last.pos, self.last.quat, curl, seconds, event, still=True))

    def fit(self, seconds: float) -> None:
        """Speed every move up by one factor if the path would take longer than ``seconds``."""
        total = sum(w.duration for w in self.waypoints)
        fixed = sum(w.duration for w in self.waypoints if w.still)
        if total > seconds:
            k = max(seconds - fixed, 1e-3) / (total - fixed)
            for w in self.waypoints:
                w.duration *= 1.0 if w.still else k

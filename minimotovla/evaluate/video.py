"""Rollout videos: the camera frames, upscaled, with the predicted chunk drawn on them.

Each frame is upscaled ``SCALE`` times. The chunk in force at that frame (the
latest one predicted at or before it) is drawn as a line of dots: its
end-effector positions (``rollout.chunk_poses``: the chunk's delta positions
integrated from q, robot base frame), taken to the world by ``T_world_base``
and projected with the episode's camera (``geometry.project_world``). The
step number and the outcome are written in the corner, the instruction along the bottom.

Format: WebM (VP8, ``cv2.VideoWriter`` fourcc ``VP80``), which the pip wheel
``opencv-python-headless`` writes; if that fails, MP4 (``mp4v``), and the
caller is told which one was written.
"""
from __future__ import annotations

import contextlib
import os
from pathlib import Path

import numpy as np

from ..geometry import project_world
from ..utils import atomic_path

SCALE = 2  # upscaling of the frames, for visibility
FORMATS = (("VP80", ".webm"), ("mp4v", ".mp4"))  # tried in order
CHUNK_BGR, PINCH_BGR, TEXT_BGR = (0, 220, 255), (80, 255, 80), (255, 255, 255)


@contextlib.contextmanager
def _quiet_stderr():
    """Silence FFmpeg's note on stderr while a writer opens ("tag VP80 is not supported ... fallback")."""
    saved = os.dup(2)
    with open(os.devnull, "w") as null:
        os.dup2(null.fileno(), 2)
        try:
            yield
        finally:
            os.dup2(saved, 2)
            os.close(saved)


def project_base(points_base, K, T_world_cam, T_world_base) -> tuple[np.ndarray, np.ndarray]:
    """Base-frame points (N, 3) -> (pixels (N, 2), camera depth (N,)) of the episode's camera."""
    p = np.asarray(points_base, float) @ T_world_base[:3, :3].T + T_world_base[:3, 3]
    return project_world(p, K, T_world_cam)


def _lines(text: str, width: int) -> list[str]:
    """``text`` broken at spaces into lines of at most ``width`` characters (a longer word stays whole)."""
    lines = []
    for word in text.split():
        if lines and len(lines[-1]) + 1 + len(word) <= width:
            lines[-1] += " " + word
        else:
            lines.append(word)
    return lines


def _text(img, text: str, x: int, y: int) -> None:
    """White text with a black outline, readable on any background. The outline is the same thin text drawn
    one pixel off in every direction: a thicker stroke would space the letters wider and drift from the white."""
    import cv2

    for dx, dy in ((-1, -1), (0, -1), (1, -1), (-1, 0), (1, 0), (-1, 1), (0, 1), (1, 1)):
        cv2.putText(img, text, (x + dx, y + dy), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, text, (x, y), cv2.FONT_HERSHEY_SIMPLEX, 0.4, TEXT_BGR, 1, cv2.LINE_AA)


def draw_frame(rgb, t: int, q, pred, K, T_world_cam, T_world_base, status: str, instruction: str = "") -> np.ndarray:
    """One video frame (BGR, upscaled): ``pred`` (k, 7) poses or None, ``q`` (7,) the current pose; the step and
    ``status`` in the top corner, the ``instruction`` along the bottom."""
    import cv2

    H, W = rgb.shape[:2]
    img = cv2.resize(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), (W * SCALE, H * SCALE), interpolation=cv2.INTER_NEAREST)
    pts = np.vstack([q[None, :3]] + ([pred[:, :3]] if pred is not None else []))  # (1 + k, 3)
    uv, z = project_base(pts, K, T_world_cam, T_world_base)
    px = [tuple(int(round(c)) for c in (u * SCALE + SCALE / 2 - 0.5, v * SCALE + SCALE / 2 - 0.5))
          for (u, v) in uv]
    for i in range(1, len(px)):
        if z[i] > 0 and z[i - 1] > 0:
            cv2.line(img, px[i - 1], px[i], CHUNK_BGR, 1, cv2.LINE_AA)
    for i, p in enumerate(px[1:], 1):
        if z[i] > 0:
            cv2.circle(img, p, 3, CHUNK_BGR, -1, cv2.LINE_AA)
    if z[0] > 0:
        cv2.circle(img, px[0], 3, PINCH_BGR, 1, cv2.LINE_AA)
    for row, text in enumerate((f"t={t}", status)):
        _text(img, text, 4, 14 + 14 * row)
    lines = _lines(instruction, max(8, img.shape[1] // 7))            # about 7 px a character at this size
    for row, text in enumerate(lines):
        _text(img, text, 4, img.shape[0] - 6 - 14 * (len(lines) - 1 - row))
    return img


def video_frames(ep, pred_q, steps, reason: str):
    """The drawn frames (BGR) of a recorded Episode ``ep`` with predictions ``pred_q`` (S, c, 7) at ``steps``."""
    steps = np.asarray(steps)
    for t in range(ep.T):
        s = int(np.searchsorted(steps, t, side="right")) - 1  # the chunk in force at frame t
        last = t == ep.T - 1
        status = ("success" if ep.success else f"failed: {reason}") if last else "running"
        yield draw_frame(ep.rgb[t], t, ep.q[t], pred_q[s] if s >= 0 else None, ep.K, ep.T_world_cam,
                         ep.T_world_base, status, ep.instruction)


class _Failed(Exception):
    """This format could not be written (the next one is tried)."""


def _try_format(out: Path, fourcc: str, frames: list, fps: float) -> bool:
    import cv2

    H, W = frames[0].shape[:2]
    try:
        with atomic_path(out) as tmp:  # nothing appears under the final name unless the whole video was written
            with _quiet_stderr():
                writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*fourcc), fps, (W, H))
            if not writer.isOpened():
                raise _Failed
            for f in frames:
                writer.write(f)
            writer.release()
            if os.path.getsize(tmp) == 0:
                raise _Failed
    except _Failed:
        return False
    return True


def write_video(path, frames: list, fps: float = 5.0) -> Path:
    """Write BGR ``frames`` to ``path`` with its suffix set to the format written; return that path."""
    for fourcc, suffix in FORMATS:
        out = Path(path).with_suffix(suffix)
        if _try_format(out, fourcc, frames, fps):
            return out
    raise RuntimeError(f"could not write a video to {path} (neither WebM/VP8 nor MP4 worked with this OpenCV)")

"""LeRobotDataset v3.0, written by hand: the features, the tables, the statistics and the MP4 files.

What a LeRobotDataset v3.0 folder holds (``codebase_version`` "v3.0" of huggingface/lerobot; every file is
plain Parquet, JSON or MP4, readable with pyarrow and any video decoder)::

    meta/info.json                          the layout: version, fps, totals, path templates, the features
    meta/stats.json                         per feature: min, max, mean, std, count, q01 q10 q50 q90 q99
    meta/tasks.parquet                      one row per task string: task (the index, pandas-style), task_index
    meta/episodes/chunk-000/file-000.parquet   one row per episode (below)
    data/chunk-000/file-000.parquet         one row per frame: the features that are not videos
    videos/<video key>/chunk-CCC/file-FFF.mp4  the camera

A frame row has the vector features (``observation.state``, ``action``: float32 lists of 7) and the five
columns every LeRobot dataset has: ``timestamp`` (float32, seconds from the episode's start),
``frame_index`` (in the episode), ``episode_index``, ``index`` (in the dataset) and ``task_index`` (int64).
An episode row says where its frames are: ``data/chunk_index``, ``data/file_index`` and the rows
``dataset_from_index`` .. ``dataset_to_index`` (end excluded) of the data files; where its video is:
``videos/<key>/chunk_index``, ``videos/<key>/file_index`` and the seconds ``videos/<key>/from_timestamp`` ..
``to_timestamp`` of that file; its ``tasks`` (a list of strings), ``length`` (frames), where its own row is
(``meta/episodes/chunk_index``, ``meta/episodes/file_index``), and its statistics as ``stats/<feature>/<stat>``.
A reader finds frame ``t`` of episode ``e`` at ``from_timestamp + timestamp`` of the episode's video.

Choices of this writer: every episode's video is a file of its own (file index = episode index within a chunk
of :data:`CHUNKS_SIZE` files, so ``from_timestamp`` is 0 and ``to_timestamp`` is length / fps); all frames
go to one data file and all episode rows to one episodes file (the datasets here are far below LeRobot's
100 MB a file). Videos are MPEG-4 part 2 (OpenCV's ``mp4v``, the codec OpenCV's wheels can write; lossy);
``info.json`` records the codec, pixel format and size read back from the first file. Statistics are exact
over the exported frames (images: per channel in [0, 1], over a grid of at most about 32 x 32 pixels of every
frame, shaped (3, 1, 1) as LeRobot's). Tasks are the episodes' instructions, numbered in order of first use.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000  # files per chunk folder
DATA_FILES_SIZE_IN_MB = 100  # LeRobot's limits on a file (its writer starts a new file past them)
VIDEO_FILES_SIZE_IN_MB = 200
FILE_PATTERN = "chunk-{chunk_index:03d}/file-{file_index:03d}"
DATA_PATH = "data/" + FILE_PATTERN + ".parquet"
VIDEO_PATH = "videos/{video_key}/" + FILE_PATTERN + ".mp4"
EPISODES_PATH = "meta/episodes/" + FILE_PATTERN + ".parquet"
TASKS_PATH = "meta/tasks.parquet"
CAMERA = "front"  # the simulator's camera (sim/scene.py: CAMERA_NAME)
VIDEO_KEY = f"observation.images.{CAMERA}"
STATE_NAMES = ["x", "y", "z", "roll", "pitch", "yaw", "gripper"]  # datasets/episode.py: q
ACTION_NAMES = ["dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper"]  # datasets/episode.py: actions
INDEX_COLUMNS = ("timestamp", "frame_index", "episode_index", "index", "task_index")
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
FOURCC = "mp4v"
CODEC_NAMES = {"FMP4": "mpeg4", "MP4V": "mpeg4", "XVID": "mpeg4", "AVC1": "h264", "H264": "h264"}  # FFmpeg's
PIXEL_FORMATS = {"I420": "yuv420p", "IYUV": "yuv420p", "YV12": "yuv420p", "NV12": "nv12", "Y42B": "yuv422p",
                 "444P": "yuv444p"}
PIXELS_PER_SIDE = 32  # the image statistics' grid


class VideoError(RuntimeError):
    """OpenCV could not write or read back an MP4 file (its FFmpeg backend or the codec is missing)."""


@dataclass(frozen=True)
class Spec:
    """What every episode of one export holds: its rate, image size and which vector features."""

    fps: int
    height: int
    width: int
    state: bool
    action: bool
    robot_type: str

    def frames(self, T: int) -> int:
        """Frames exported of an episode of T: T - 1 with actions (the last frame has none), else T."""
        return T - 1 if self.action else T

    def features(self, video: dict) -> dict:
        """The ``features`` of info.json; ``video``: :func:`video_info` of the first file."""
        out = {VIDEO_KEY: {"dtype": "video", "shape": [self.height, self.width, 3],
                           "names": ["height", "width", "channels"], "info": video}}
        if self.state:
            out["observation.state"] = {"dtype": "float32", "shape": [7], "names": STATE_NAMES}
        if self.action:
            out["action"] = {"dtype": "float32", "shape": [7], "names": ACTION_NAMES}
        out["timestamp"] = {"dtype": "float32", "shape": [1], "names": None}
        out.update({k: {"dtype": "int64", "shape": [1], "names": None} for k in INDEX_COLUMNS[1:]})
        return out

    def vector_columns(self) -> list[str]:
        return ["observation.state"] * self.state + ["action"] * self.action


def info_json(spec: Spec, episodes: int, frames: int, tasks: int, video: dict) -> dict:
    """The content of meta/info.json."""
    return {"codebase_version": CODEBASE_VERSION, "robot_type": spec.robot_type, "total_episodes": episodes,
            "total_frames": frames, "total_tasks": tasks, "chunks_size": CHUNKS_SIZE,
            "data_files_size_in_mb": DATA_FILES_SIZE_IN_MB, "video_files_size_in_mb": VIDEO_FILES_SIZE_IN_MB,
            "fps": spec.fps, "splits": {"train": f"0:{episodes}"}, "data_path": DATA_PATH,
            "video_path": VIDEO_PATH, "features": spec.features(video)}


def chunk_file(i: int) -> dict:
    """The chunk and file index of the ``i``-th file of a kind."""
    return {"chunk_index": i // CHUNKS_SIZE, "file_index": i % CHUNKS_SIZE}


# ------------------------------------------------------------------ frames and episodes
def frame_columns(spec: Spec, q, actions, n: int, episode: int, start: int, task: int) -> dict:
    """The data columns of one episode's ``n`` exported frames, as numpy arrays; ``start``: its first index."""
    cols = {}
    if spec.state:
        cols["observation.state"] = np.asarray(q[:n], np.float32)
    if spec.action:
        cols["action"] = np.asarray(actions[:n], np.float32)
    frame = np.arange(n, dtype=np.int64)
    cols["timestamp"] = (frame / spec.fps).astype(np.float32)
    cols["frame_index"] = frame
    cols["episode_index"] = np.full(n, episode, np.int64)
    cols["index"] = start + frame
    cols["task_index"] = np.full(n, task, np.int64)
    return cols


def frames_table(cols: dict) -> pa.Table:
    """The data file's table: vectors as fixed-size float32 lists, the index columns as scalars."""
    arrays = {}
    for key, values in cols.items():
        if values.ndim == 2:
            flat = pa.array(values.reshape(-1), pa.float32())
            arrays[key] = pa.FixedSizeListArray.from_arrays(flat, values.shape[1])
        else:
            arrays[key] = pa.array(values)
    return pa.table(arrays)


def episode_row(spec: Spec, episode: int, task: str, n: int, start: int, stats: dict) -> dict:
    """One row of the episodes file (its video is file ``episode`` of its kind, from second 0)."""
    video = chunk_file(episode)
    row = {"episode_index": episode, "tasks": [task], "length": n, "data/chunk_index": 0, "data/file_index": 0,
           "dataset_from_index": start, "dataset_to_index": start + n,
           f"videos/{VIDEO_KEY}/chunk_index": video["chunk_index"],
           f"videos/{VIDEO_KEY}/file_index": video["file_index"],
           f"videos/{VIDEO_KEY}/from_timestamp": 0.0, f"videos/{VIDEO_KEY}/to_timestamp": n / spec.fps,
           "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0}
    for key, feature in stats.items():
        row.update({f"stats/{key}/{name}": value for name, value in feature.items()})
    return row


# ------------------------------------------------------------------ statistics
def vector_stats(values) -> dict:
    """min, max, mean, std, count and the quantiles of ``values`` (n,) or (n, d), over the frames, as lists."""
    x = np.asarray(values, np.float64).reshape(len(values), -1)
    out = {"min": x.min(0), "max": x.max(0), "mean": x.mean(0), "std": x.std(0)}
    out.update({f"q{round(q * 100):02d}": np.quantile(x, q, axis=0) for q in QUANTILES})
    out = {k: v.tolist() for k, v in out.items()}
    out["count"] = [len(x)]
    return out


def pixel_sample(rgb: np.ndarray) -> np.ndarray:
    """(T, H, W, 3) uint8 -> (P, 3) float in [0, 1]: every frame's pixels on a grid of about 32 x 32."""
    step = max(1, min(rgb.shape[1], rgb.shape[2]) // PIXELS_PER_SIDE)
    return rgb[:, ::step, ::step].reshape(-1, 3) / 255.0


def image_stats(pixels: np.ndarray, frames: int) -> dict:
    """Per-channel statistics of a pixel sample, each shaped (3, 1, 1); ``count``: the frames they come from."""
    out = {k: [[[c]] for c in v] for k, v in vector_stats(pixels).items() if k != "count"}
    out["count"] = [frames]
    return out


def stats_of(cols: dict, pixels: np.ndarray, frames: int) -> dict:
    """The statistics of every feature: the data columns and the camera."""
    return {VIDEO_KEY: image_stats(pixels, frames), **{k: vector_stats(v) for k, v in cols.items()}}


# ------------------------------------------------------------------ files
def episodes_table(rows: list[dict]) -> pa.Table:
    """The episodes file's table, from :func:`episode_row` dicts."""
    return pa.Table.from_pylist(rows)


def write_parquet(table: pa.Table, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, path, compression="snappy")


def write_json(data: dict, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=4) + "\n")


def tasks_table(tasks: list[str]) -> pa.Table:
    """meta/tasks.parquet: columns ``task_index`` and ``task``, with the pandas metadata that makes ``task``
    the index for a pandas reader (LeRobot reads the file with pandas and looks a task up by its string)."""
    pandas_meta = {"index_columns": ["task"], "column_indexes": [
        {"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "object",
         "metadata": {"encoding": "UTF-8"}}], "columns": [
        {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64",
         "metadata": None},
        {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": None}]}
    table = pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()), "task": pa.array(tasks, pa.string())})
    return table.replace_schema_metadata({"pandas": json.dumps(pandas_meta)})


def write_video(frames: np.ndarray, path: Path, fps: int) -> None:
    """(n, H, W, 3) RGB uint8 -> an MP4 file at ``fps`` (OpenCV's FFmpeg backend, fourcc :data:`FOURCC`)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    height, width = frames.shape[1:3]
    writer = cv2.VideoWriter(str(path), cv2.CAP_FFMPEG, cv2.VideoWriter_fourcc(*FOURCC), float(fps), (width, height))
    if not writer.isOpened():
        raise VideoError(f"OpenCV cannot write {FOURCC} MP4 files of {width}x{height} here (no FFmpeg backend?)")
    try:
        for frame in frames:
            writer.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
    finally:
        writer.release()


def _fourcc(capture, prop) -> str:
    code = int(capture.get(prop))
    return code.to_bytes(4, "little").decode("ascii", "replace").strip("\x00 ").upper()


def video_info(path: Path, frames: int) -> dict:
    """The ``info`` of the video feature, read back from the file written (and checked: its frame count)."""
    capture = cv2.VideoCapture(str(path), cv2.CAP_FFMPEG)
    try:
        if not capture.isOpened():
            raise VideoError(f"OpenCV cannot read back the video it wrote: {path}")
        codec, pix = _fourcc(capture, cv2.CAP_PROP_FOURCC), _fourcc(capture, cv2.CAP_PROP_CODEC_PIXEL_FORMAT)
        size = int(capture.get(cv2.CAP_PROP_FRAME_HEIGHT)), int(capture.get(cv2.CAP_PROP_FRAME_WIDTH))
        count, fps = int(capture.get(cv2.CAP_PROP_FRAME_COUNT)), round(capture.get(cv2.CAP_PROP_FPS))
    finally:
        capture.release()
    if count != frames:
        raise VideoError(f"{path} holds {count} frames, {frames} were written")
    return {"video.height": size[0], "video.width": size[1], "video.codec": CODEC_NAMES.get(codec, codec.lower()),
            "video.pix_fmt": PIXEL_FORMATS.get(pix, pix.lower()), "video.is_depth_map": False, "video.fps": fps,
            "video.channels": 3, "has_audio": False}

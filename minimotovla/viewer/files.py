"""What a path holds, for the viewer: episodes, lifted clouds, rollouts and predictions.

:func:`open_path` turns any of these into a :class:`Catalog` (groups of episodes,
each with the files behind it), and ``Catalog.recording(episode, group)`` loads
one into a :class:`~minimotovla.viewer_scene.Recording` with every layer found,
noting what is missing:

- an episode ``.npz`` (its lifted clouds are found under ``lifted/`` beside ``datasets/``);
- an episode dataset folder (``manifest.json`` + ``ep_*.npz``) or a folder of them;
- a lifted dataset folder ``lifted/<preset>/<dataset>[/<variant>]`` (point-cloud
  ``.npz`` files; each variant becomes a layer; the source episode is looked up
  in ``extra["episode_path"]``, else in the ``datasets/`` twin folder);
- an evaluation result folder (rollouts + predictions; the format is ``datasets/results.py``).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from ..datasets.episode import load_episode
from ..datasets.npz import load_npz
from ..datasets.pointcloud import PointCloudError, load_pointcloud
from ..datasets.results import PRED_SUFFIX, load_predictions
from ..utils import BadInput, safe_child
from .meshes import ViewerError
from .recording import Recording


def npz_kind(path: Path) -> str | None:
    """"episode", "pointcloud", "predictions" or None (not one of ours), from the metadata only."""
    if path.name.endswith(PRED_SUFFIX):
        return "predictions"
    try:
        _, meta = load_npz(path, ValueError, "npz", only=())     # the metadata only, its header checked first
    except ValueError:
        return None
    return "episode" if "body_names" in meta else "pointcloud" if "query_frame" in meta else None


@dataclass
class Entry:
    """The files behind one episode of a catalog."""

    episode: Path | None                        # the episode file (None: not found)
    pointclouds: list = field(default_factory=list)  # lifted dynamic point clouds of it
    predictions: Path | None = None             # its .pred.npz (result folders)


@dataclass
class Catalog:
    """What a path holds: groups (models of a result folder, or datasets) of episodes."""

    kind: str                                   # "episode", "dataset", "lifted" or "results"
    root: Path                                  # the path given
    entries: dict = field(default_factory=dict)  # group -> {episode file name -> Entry}
    notes: list = field(default_factory=list)   # what is missing, for the whole path

    @property
    def groups(self) -> list:
        return sorted(self.entries)

    @property
    def group_label(self) -> str:
        return "model" if self.kind == "results" else "dataset"

    def episodes(self, group: str | None = None) -> list:
        return sorted(self.entries[group if group is not None else self.groups[0]])

    def recording(self, episode: str | None = None, group: str | None = None) -> Recording:
        """Load one episode with every layer found for it (and say what is missing)."""
        group = self.groups[0] if group is None else group
        if group not in self.entries:
            raise ViewerError(f"no {self.group_label} {group!r} in {self.root}; have {self.groups}")
        episode = self.episodes(group)[0] if episode is None else episode
        if episode not in self.entries[group]:
            raise ViewerError(f"no episode {episode!r} in {group or self.root}; have {self.episodes(group)[:5]}...")
        return _build_recording(self.entries[group][episode], self, group, episode)


def _build_recording(entry: Entry, cat: Catalog, group: str, name: str) -> Recording:
    pcs = [load_pointcloud(p) for p in entry.pointclouds]
    title = f"{group} / {name}" if group else name
    if entry.episode is not None:
        rec = Recording.from_episode(load_episode(entry.episode))
        rec.title = f"{title} - {rec.info['task']}"
    elif pcs:
        pc = pcs[0]
        H, W = (max(int(round(2 * c + 1)), 1) for c in (pc.K[1, 2], pc.K[0, 2]))  # pixel centres: c = (size - 1) / 2
        rec = Recording.camera_only(pc.T, pc.K, pc.T_world_cam, (H, W), title=title)
        rec.notes.append(f"source episode {pc.episode!r} not found: scene and images not shown")
    else:
        raise ViewerError(f"{name}: neither an episode nor point clouds to show")
    rec.notes.extend(cat.notes)
    depth_counts = {}
    for pc in pcs:
        depth_counts[pc.depth_source] = depth_counts.get(pc.depth_source, 0) + 1
    for path, pc in zip(entry.pointclouds, pcs):
        label = f"lifted {pc.depth_source}"
        rec.add_pointcloud(pc, name=label if depth_counts[pc.depth_source] == 1 else f"{label} ({path.parent.name})")
    if not pcs and cat.kind != "results":
        rec.notes.append("no lifted point clouds for this episode (run `python -m minimotovla lift`)")
    if cat.kind == "results":
        _add_predictions(rec, entry, group)
    return rec


def _add_predictions(rec: Recording, entry: Entry, group: str) -> None:
    if entry.predictions is None:
        rec.notes.append(f"no predictions for {group}: no {entry.episode.name[:-4]}{PRED_SUFFIX} beside the rollout")
        return
    pred = load_predictions(entry.predictions)
    if pred["model"]:
        rec.title += f" [{pred['model']}]"  # the model's display name, e.g. "MotoVLA (R+H)"
    if "pred_points" in pred:
        rec.add_points("predicted points", pred["pred_points"], frame="camera", steps=pred["steps"])
    else:
        rec.notes.append(f"{group} predicts no point clouds (actions only)")
    if "pred_q" in pred:
        rec.add_path("predicted actions", pred["pred_q"], steps=pred["steps"])
    else:
        rec.notes.append(f"{group} predicts no actions (point clouds only)")


def _source_episode(pc_path: Path) -> Path | None:
    """The episode a lifted cloud came from: the ``datasets/`` twin of its
    ``lifted/<preset>/<dataset>/<variant>/`` folder. (The absolute ``extra["episode_path"]``
    that ``lift`` records is not followed: no path read from a file's content is trusted.)"""
    try:
        pc = load_pointcloud(pc_path)
        name = safe_child(pc_path.parent, pc.episode or pc_path.name, "episode name").name
    except (PointCloudError, BadInput):
        return None
    parts = pc_path.resolve().parent.parts
    for i in range(len(parts) - 1, -1, -1):
        if parts[i] == "lifted":
            rel = parts[i + 1:]
            for k in range(len(rel), -1, -1):  # drop trailing folders (the variant) until it exists
                cand = Path(*parts[:i], "datasets", *rel[:k], name)
                if cand.is_file():
                    return cand
    return None


def _lifted_of(ep_path: Path) -> list:
    """Lifted clouds of an episode: ``lifted/<...>/<variant>/<name>`` twins of ``datasets/<...>/<name>``."""
    parts = ep_path.resolve().parent.parts
    if "datasets" not in parts:
        return []
    i = len(parts) - 1 - parts[::-1].index("datasets")
    lifted = Path(*parts[:i], "lifted", *parts[i + 1:])
    return sorted(p for p in lifted.glob(f"*/{ep_path.name}") if npz_kind(p) == "pointcloud")


_EXPECTED = ("an episode .npz, an episode dataset folder (manifest.json + ep_*.npz), "
             "a lifted dataset folder (point-cloud .npz files) or an evaluation result folder (<model>/ep_*.npz)")


def open_path(path) -> Catalog:
    """Read what ``path`` holds into a :class:`Catalog` (clear ViewerError if nothing viewable)."""
    path = Path(path).expanduser()
    if not path.exists():
        raise ViewerError(f"path not found: {path} (expected {_EXPECTED})")
    if path.is_file():
        return _open_file(path)
    dirs = _scan(path)
    if not dirs:
        raise ViewerError(f"nothing to view in {path}: no episode or point-cloud files (expected {_EXPECTED})")
    if any(kind == "pointcloud" for kind, _ in dirs.values()):
        return _open_lifted(path, dirs)
    return _open_episodes(path, dirs)


def _open_file(path: Path) -> Catalog:
    kind = npz_kind(path) if path.suffix == ".npz" else None
    if kind is None and path.suffix == ".npz":
        try:                                                     # a damaged file: say what is wrong with it
            load_npz(path, ViewerError, "npz", only=())
        except ViewerError as exc:
            raise ViewerError(f"{exc} (expected {_EXPECTED})") from None
    if kind is None:
        raise ViewerError(f"{path} is not an episode, point-cloud or predictions file (expected {_EXPECTED})")
    if kind == "pointcloud":
        return Catalog("lifted", path, {"": {path.name: Entry(_source_episode(path), [path])}})
    if kind == "predictions":
        ep = path.with_name(path.name[: -len(PRED_SUFFIX)] + ".npz")
        if not ep.is_file():
            raise ViewerError(f"predictions {path} have no rollout episode beside them ({ep.name} missing)")
        return Catalog("results", path, {path.parent.name: {ep.name: Entry(ep, [], path)}})
    pred = path.with_name(path.stem + PRED_SUFFIX)
    cat = Catalog("results" if pred.is_file() else "episode", path,
                  {path.parent.name if pred.is_file() else "": {path.name: Entry(path, _lifted_of(path),
                                                                                  pred if pred.is_file() else None)}})
    return cat


def _scan(root: Path, depth: int = 3) -> dict:
    """Folders under ``root`` (itself included, ``depth`` levels) holding our .npz files:
    folder -> (kind of its first file, [files])."""
    found, folders = {}, [root]
    for _ in range(depth + 1):
        nxt = []
        for d in folders:
            files = sorted(p for p in d.glob("*.npz") if not p.name.endswith(PRED_SUFFIX) and not p.name.startswith("."))
            kind = npz_kind(files[0]) if files else None
            if kind is not None:
                found[d] = (kind, files)
            nxt += sorted(p for p in d.iterdir() if p.is_dir() and not p.name.startswith("."))
        folders = nxt
    return found


def _group_name(root: Path, d: Path) -> str:
    return "" if d == root else d.relative_to(root).as_posix()


def _open_episodes(root: Path, dirs: dict) -> Catalog:
    results = (root / "results.json").is_file() or any(root.rglob(f"*{PRED_SUFFIX}"))
    cat = Catalog("results" if results else "dataset", root)
    for d, (kind, files) in dirs.items():
        if kind != "episode":
            continue
        preds = {f.name: f.with_name(f.stem + PRED_SUFFIX) for f in files}
        cat.entries[_group_name(root, d)] = {
            f.name: Entry(f, _lifted_of(f), preds[f.name] if preds[f.name].is_file() else None) for f in files}
        if results and not any(f.with_name(f.stem + PRED_SUFFIX).is_file() for f in files):
            cat.notes.append(f"{_group_name(root, d) or root.name}: no predictions saved (only the rollouts)")
    if not cat.entries:
        raise ViewerError(f"nothing to view in {root} (expected {_EXPECTED})")
    return cat


def _open_lifted(root: Path, dirs: dict) -> Catalog:
    """Variant folders with the same parent are one group; their clouds of one episode are layers."""
    cat = Catalog("lifted", root)
    for d, (kind, files) in dirs.items():
        if kind != "pointcloud":
            continue
        group = cat.entries.setdefault(_group_name(root, d.parent) if d != root else "", {})
        for f in files:
            entry = group.setdefault(f.name, Entry(None))
            entry.pointclouds.append(f)
    for group in cat.entries.values():
        for entry in group.values():
            entry.episode = _source_episode(entry.pointclouds[0])
    if all(e.episode is None for g in cat.entries.values() for e in g.values()):
        cat.notes.append("source episodes not found (expected under outputs/datasets/): showing point clouds only")
    return cat

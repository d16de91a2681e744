"""Stage 0's data: toy vision-language questions over rendered scenes, and the vocabulary.

PaliGemma arrives pretrained on web data; here "stage 0" stands in for that.
Scenes come from ``build_world(seed)`` (objects present or absent per seed).
Every scene yields three kinds of question, PaliGemma-style:

=======================  ==============================================================
prompt                   answer
=======================  ==============================================================
``detect red cube``      ``<locY0><locX0><locY1><locX1> red cube`` (box of its visible pixels)
``is there a cup``       ``yes`` / ``no``
``list objects``         ``red cube ; plate ; button`` (visible objects, table order)
=======================  ==============================================================

**Manipulation scenes.** In a share ``Stage0Settings.manip`` of the scenes (drawn per seed) the
scripted robot expert first works on one of the in-domain tasks for a random number of control
steps, so the arm hovers over, occludes, grasps and carries objects when the image is taken. Stage 0
without them located objects to 1.6 px at an episode's start but to 4-7 px (median) once the gripper
was near the object, the frames where a policy needs it most (docs/experiments.md, "Why the image
policies fail"). Only images and boxes come from these scenes, never actions.

Every object of the world (cup and button included, though no demonstration
uses the cup) appears in the questions. Boxes come from the renderer's
segmentation, so "visible" means at least ``MIN_PIXELS`` pixels of the
render; objects on the table but hidden (e.g. behind the arm) are left out
of the questions rather than answered wrongly.

Seeds: training scenes ``TRAIN_SEED_START + i``, validation scenes ``VAL_SEED_START + i``
(settings are chosen on these), held-out scenes ``HELDOUT_SEED_START + i`` (the reported
table only); all far from the dataset seeds (below
``sim.EVAL_SEED_START`` = 1e6) and from the evaluation seeds (1e6 upwards,
a few thousand at most).

Every scene also keeps the renderer's segmentation as object labels (0 background, j + 1
object j) at the render size: stage 0's per-patch auxiliary loss (:func:`aux_labels`)
classifies small cells of each image patch into these classes. Without that dense
signal the question answering alone left the VLM close to blind on held-out scenes. The
same cell labels give the referring loss its targets (:func:`referring_targets`: which image
tokens show the object a question names).

Rendered scenes are cached in ``outputs_root()/stage0/<preset>/<split>_<S>px.npz``; a
damaged cache is rendered again (with a ``note:`` on stderr), a stale one silently.
"""
from __future__ import annotations

import sys
import zipfile
from dataclasses import asdict, dataclass, replace

import numpy as np
import torch
import torch.nn.functional as F

from ..model.config import ModelConfig, model_config
from ..model.tokenizer import N_LOC_BINS, Tokenizer, loc_token
from ..model.vlm import images_from_uint8
from ..presets import pick
from ..utils import BadInput, atomic_path, outputs_root
from .paraphrase import words  # noqa: F401 (``red_cube`` -> ``red cube``; grounding and stage0_eval read it here)

TRAIN_SEED_START = 3_000_000    # stage-0 training scenes
VAL_SEED_START = 3_250_000      # stage-0 validation scenes (settings are chosen here, never on held-out)
HELDOUT_SEED_START = 3_500_000  # stage-0 held-out scenes (accuracy report)
MIN_PIXELS = 12                 # visible pixels (at the render size) for an object to count as present
KINDS = ("detect", "exists", "list")
KIND_WEIGHTS = (0.4, 0.3, 0.3)  # how often each question kind is drawn in training


@dataclass(frozen=True)
class Stage0Settings:
    n_train: int             # training scenes
    n_heldout: int           # held-out scenes (the accuracy report)
    steps: int               # optimiser steps
    batch: int               # images per batch
    per_image: int           # questions asked about each image of a batch
    lr: float                # peak learning rate (warm-up, cosine decay)
    aux_weight: float = 1.0  # weight of the per-patch segmentation loss beside the answers' (0 = off: ablation)
    pack: bool = False       # True: the old packed rows (image tokens see no prompt in training only)
    loc_init: bool = True    # location tokens start with smooth embeddings (neighbouring bins alike); False: random
    loc_sigma: float = 1.0   # soft location targets: std (in bins) of a Gaussian over the bins; 0 = one-hot
    schedule: str = "cosine"  # learning rate after warm-up: "cosine" decay to 10 %, or "wsd" (constant, then a
                              # linear decay to 10 % over the last 20 % of the steps; measured: stage0.lr_at)
    n_val: int = 0           # validation scenes (choosing settings; 0 = none)
    ref_weight: float = 1.0  # weight of the referring loss (image tokens point at the object the prompt names; 0 = off)
    manip: float = 0.0       # share of scenes where the scripted expert first moves the arm (module docstring)
    ground: float = 0.0      # share of the questions that are ``ground <instruction>`` (train/paraphrase.py; 0: none,
                             # the shipped backbone's recipe)


STAGE0 = {
    "tiny": Stage0Settings(n_train=6, n_heldout=4, steps=3, batch=2, per_image=3, lr=1e-3),
    "smoke": Stage0Settings(n_train=16, n_heldout=6, steps=6, batch=4, per_image=3, lr=1e-3),
    "classroom": Stage0Settings(n_train=3000, n_heldout=100, steps=6600, batch=8, per_image=4, lr=2e-3, n_val=100,
                                manip=0.5),
}


def stage0_settings(preset: str | None = None) -> dict:
    """The preset's :class:`Stage0Settings` as a plain dict (a copy: safe to update)."""
    return asdict(pick(STAGE0, preset))


def aux_classes() -> int:
    """Classes of the per-patch segmentation head: every object of the world + background."""
    return len(object_names()) + 1


def stage0_config(preset: str, vocab_size: int) -> ModelConfig:
    """The preset's model config with stage 0's segmentation head (objects + background)."""
    cfg = model_config(preset, vocab_size=vocab_size)
    cfg.vlm = replace(cfg.vlm, vision=replace(cfg.vlm.vision, aux_classes=aux_classes()))
    return cfg


def object_names() -> list[str]:
    """Every object of the world, in the table's order (``sim.scene.OBJECTS``)."""
    from ..sim.scene import OBJECTS

    return list(OBJECTS)


def template_texts() -> list[str]:
    """Every prompt and answer word stage 0 can produce (for the tokenizer)."""
    names = [words(o) for o in object_names()]
    return ([f"detect {n}" for n in names] + [f"is there a {n}" for n in names]
            + ["list objects", "yes no ;"] + names)


# ----------------------------------------------------------------------------- scenes
def _object_masks(world, seg_body) -> dict[str, np.ndarray]:
    """(H, W) bool mask of every object's visible pixels (its body and child bodies)."""
    root = world.model.body_rootid
    body_root = np.where(seg_body >= 0, root[np.clip(seg_body, 0, None)], -1)
    return {o: body_root == world.model.body(o).id for o in object_names()}


MANIP_STREAM = 7070  # second key of a scene's manipulation draw (share, task, steps)
MANIP_MAX_STEPS = 45  # the expert works at most this many control steps (it finishes pick-and-place in 21-43)


def tasks_for_manip() -> list[str]:
    """The tasks the expert works on in manipulation scenes: the in-domain (labeled) ones."""
    from ..sim import tasks_for

    return sorted(tasks_for("labeled"))


def posed_world(seed: int, render_size, manip: float = 0.0):
    """The world of scene ``seed``: with probability ``manip`` (drawn from the seed) the scripted expert
    has first worked on a random in-domain task for 0..MANIP_MAX_STEPS control steps."""
    from ..sim import build_world
    from ..sim.expert import RobotExpert

    rng = np.random.default_rng([int(seed), MANIP_STREAM])
    if rng.random() >= manip:
        return build_world(seed, image_size=render_size)
    tasks = tasks_for_manip()
    world = build_world(seed, tasks[int(rng.integers(len(tasks)))], image_size=render_size)
    expert = RobotExpert(world, world.task, np.random.default_rng([int(seed), MANIP_STREAM, 1]))
    for t in range(int(rng.integers(MANIP_MAX_STEPS + 1))):
        if expert.done(world, t):
            break
        world.step(expert.act(world, t))
    return world


def render_scene(seed: int, render_size=(192, 192), manip: float = 0.0) -> dict:
    """One scene: rgb (H, W, 3) uint8; labels (H, W) int8 (0 background, j + 1 object j);
    per object: on the table, visible pixels, box (y0, x0, y1, x1) and projected centre (y, x),
    both in [0, 1] of the image. ``manip``: :func:`posed_world`."""
    world = posed_world(seed, render_size, manip)
    obs = world.render()
    H, W = render_size
    names = object_names()
    boxes, pixels = np.zeros((len(names), 4), np.float32), np.zeros(len(names), np.int32)
    labels = np.zeros((H, W), np.int8)
    for i, mask in enumerate(_object_masks(world, obs["seg_body"]).values()):
        labels[mask] = i + 1
        ys, xs = np.nonzero(mask)
        pixels[i] = len(ys)
        if len(ys):
            boxes[i] = [ys.min() / H, xs.min() / W, (ys.max() + 1) / H, (xs.max() + 1) / W]
    on_table = np.array([o in world.objects for o in names])
    uv, _ = world.project(np.stack([world.body_pose(o)[0] for o in names]))      # (O, 2) pixels (u, v)
    centres = np.stack([uv[:, 1] / H, uv[:, 0] / W], 1).astype(np.float32)      # (O, 2) (y, x) in [0, 1]
    world.close()
    return {"rgb": obs["rgb"], "labels": labels, "on_table": on_table, "pixels": pixels, "boxes": boxes,
            "centres": centres}


def render_scenes(seeds, image_size: int, render_size=(192, 192), progress: bool = True, manip: float = 0.0) -> dict:
    """Render ``seeds`` and resize the images to the VLM input (as :func:`model.preprocess_image` does)."""
    from tqdm import tqdm

    out = {k: [] for k in ("rgb", "labels", "on_table", "pixels", "boxes", "centres")}
    for s in tqdm(list(seeds), desc="stage-0 scenes", disable=not progress, leave=False):
        scene = render_scene(int(s), render_size, manip)
        for k in out:
            out[k].append(scene[k])
    rgb = images_from_uint8(np.stack(out["rgb"]))                                       # (N, 3, H, W)
    small = F.interpolate(rgb, size=(image_size, image_size), mode="bilinear", antialias=True, align_corners=False)
    out["rgb"] = (small.clamp(0, 1) * 255).round().byte().permute(0, 2, 3, 1).numpy()    # (N, S, S, 3)
    out = {k: np.stack(v) if k != "rgb" else v for k, v in out.items()}
    out["seeds"] = np.asarray(list(seeds), np.int64)
    out["render_size"] = np.asarray(render_size, np.int64)
    out["manip"] = np.asarray(manip, np.float64)
    return out


SCENE_SPLITS = ("train", "val", "heldout")  # training, choosing settings, the reported table
CACHE_KEYS = {"rgb", "labels", "on_table", "pixels", "boxes", "centres", "seeds", "render_size", "manip"}


def load_scenes(split: str, preset: str | None = None, image_size: int = 96, root=None,
                progress: bool = True) -> dict:
    """The cached scenes of ``split`` (``train``, ``val`` or ``heldout``) for ``preset``, rendered if missing."""
    if split not in SCENE_SPLITS:
        raise ValueError(f"split must be one of {', '.join(SCENE_SPLITS)}, got {split!r}")
    settings = stage0_settings(preset)
    n, start = {"train": (settings["n_train"], TRAIN_SEED_START), "val": (settings["n_val"], VAL_SEED_START),
                "heldout": (settings["n_heldout"], HELDOUT_SEED_START)}[split]
    if n == 0:
        raise BadInput(f"the {preset!r} preset has no stage-0 {split} scenes")
    seeds = np.arange(start, start + n)
    path = (root or outputs_root()) / "stage0" / (preset or "default") / f"{split}_{image_size}px.npz"
    if path.exists():
        try:
            with np.load(path, allow_pickle=False) as f:
                cached = {k: f[k] for k in f.files}
            if CACHE_KEYS <= set(cached) and np.array_equal(cached["seeds"], seeds) \
                    and cached["rgb"].shape[1] == image_size and float(cached["manip"]) == settings["manip"]:
                return cached                                     # else stale (other seeds, size, no labels)
        except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:   # damaged: render again, say so
            print(f"note: stage-0 scene cache {path} is damaged ({type(exc).__name__}); rendering it again",
                  file=sys.stderr)
    scenes = render_scenes(seeds, image_size, progress=progress, manip=settings["manip"])
    with atomic_path(path) as tmp:
        np.savez_compressed(tmp, **scenes)
    return scenes


def aux_labels(labels: np.ndarray, grid: int) -> np.ndarray:
    """Segmentation (N, H, W) -> (N, grid, grid) int64 cell labels: the class covering most
    of each cell's pixels (ties go to the lower id, background first). ``grid`` = tokens per
    side x cells per token side; H and W must be multiples of it."""
    N, H, W = labels.shape
    if H % grid or W % grid:
        raise ValueError(f"render size {H}x{W} is not a multiple of the aux grid {grid}")
    sy, sx = H // grid, W // grid
    cells = labels.reshape(N, grid, sy, grid, sx).transpose(0, 1, 3, 2, 4).reshape(N, grid, grid, sy * sx)
    counts = np.stack([(cells == k).sum(-1) for k in range(aux_classes())], -1)  # (N, G, G, K)
    return counts.argmax(-1)


def aux_grid(vision_cfg) -> int:
    """Cells per side of the aux labels: token grid x cells per token."""
    return vision_cfg.image_size // vision_cfg.patch_size * vision_cfg.aux_cells


# ----------------------------------------------------------------------------- questions
def box_to_answer(box, n_loc: int) -> str:
    """Box (y0, x0, y1, x1) in [0, 1] -> four location tokens (bin = floor(v K), clipped)."""
    bins = np.clip(np.floor(np.asarray(box) * n_loc), 0, n_loc - 1).astype(int)
    return "".join(loc_token(b) for b in bins)


def flip_box(box):
    """The box of the mirrored image (x -> 1 - x)."""
    y0, x0, y1, x1 = box
    return np.array([y0, 1 - x1, y1, 1 - x0], np.float32)


def questions(scenes: dict, i: int, n_loc: int, flip: bool = False) -> list[tuple[str, str, str, int]]:
    """Every unambiguous (kind, prompt, answer, object index) of scene ``i`` (of its mirror image if ``flip``)."""
    names, out = object_names(), []
    visible = scenes["pixels"][i] >= MIN_PIXELS
    ambiguous = scenes["on_table"][i] & ~visible            # on the table but (nearly) hidden
    for j, name in enumerate(names):
        if visible[j]:
            box = flip_box(scenes["boxes"][i, j]) if flip else scenes["boxes"][i, j]
            out.append(("detect", f"detect {words(name)}", f"{box_to_answer(box, n_loc)} {words(name)}", j))
        if not ambiguous[j]:
            out.append(("exists", f"is there a {words(name)}", "yes" if visible[j] else "no", j))
    if not ambiguous.any():
        out.append(("list", "list objects", " ; ".join(words(names[j]) for j in np.nonzero(visible)[0]), -1))
    return out


def sample_batch(scenes: dict, tok, batch: int, rng: np.random.Generator, augment: bool = True):
    """A training batch: images (B, 3, S, S) in [0, 1] and tokens, ar, valid, targets (B, T).

    With ``augment`` half the images are mirrored left-right (boxes mirrored with them).
    """
    prompts, answers, idx, flips = [], [], [], []
    while len(prompts) < batch:
        i, flip = int(rng.integers(len(scenes["seeds"]))), bool(augment and rng.random() < 0.5)
        kind = KINDS[rng.choice(len(KINDS), p=KIND_WEIGHTS)]
        qs = [q for q in questions(scenes, i, tok.n_loc, flip) if q[0] == kind]
        if qs:
            _, p, a, _ = qs[int(rng.integers(len(qs)))]
            prompts.append(p), answers.append(a), idx.append(i), flips.append(flip)
    images = images_from_uint8(scenes["rgb"][idx])  # (B, 3, S, S)
    flips = torch.tensor(flips)
    images[flips] = images[flips].flip(-1)
    return (images, *tok.encode_qa(prompts, answers))


def _pick_questions(scenes, i, tok, per_image, rng, flip, with_object: bool = False):
    """``per_image`` distinct (prompt, answer) of scene i, drawn so each kind gets its ``KIND_WEIGHTS`` share
    (``with_object``: (prompt, answer, object index or -1))."""
    qs = questions(scenes, i, tok.n_loc, flip)
    w = np.array([KIND_WEIGHTS[KINDS.index(q[0])] / sum(q2[0] == q[0] for q2 in qs) for q in qs])
    pick_ = rng.choice(len(qs), size=min(per_image, int((w > 0).sum())), replace=False, p=w / w.sum())
    return [(qs[k][1], qs[k][2], qs[k][3]) if with_object else (qs[k][1], qs[k][2]) for k in pick_]


def referring_targets(cells: torch.Tensor, objects: torch.Tensor, cells_per_token: int) -> torch.Tensor:
    """Which image tokens show the object a question names: cell labels (B, G, G) of each row's image
    and the object index (B,) of each row (-1: the question names none) -> (B, P) the share of each
    token's cells labelled with that object (0 where it is absent; rows without an object all 0)."""
    B, G, c = cells.shape[0], cells.shape[1], cells_per_token
    hit = (cells == (objects[:, None, None] + 1)) & (objects[:, None, None] >= 0)        # (B, G, G)
    g = G // c
    return hit.view(B, g, c, g, c).float().mean((2, 4)).reshape(B, g * g)                # (B, P) row-major


def sample_rows(scenes: dict, tok, n_images: int, per_image: int, rng: np.random.Generator,
                augment: bool = True, aux: np.ndarray | None = None, ground: float = 0.0) -> dict:
    """A training batch of ``n_images`` images and ``per_image`` questions about each, one
    question per row with the true prefix-LM (image tokens see their prompt, as at inference).
    ``ground``: each question is, with this probability, a grounding question instead (``ground
    <instruction>``, ``train/paraphrase.py``; it names no object of the image: no referring target).

    Returns dict(images (B_img, 3, S, S) in [0, 1]; tokens, ar, valid, targets (B, T);
    image_index (B,) the image of each row; objects (B,) the object each question names (-1: none);
    aux (B_img, G, G) cell labels if ``aux`` (N, G, G) given).
    Mirrored images (``augment``) get mirrored boxes and labels.
    """
    rows, idx, flips, index = [], [], [], []
    for b in range(n_images):
        i, flip = int(rng.integers(len(scenes["seeds"]))), bool(augment and rng.random() < 0.5)
        qa = _pick_questions(scenes, i, tok, per_image, rng, flip, with_object=True)
        if ground > 0:
            from .paraphrase import ground_questions

            qa = [(*ground_questions(rng, 1)[0], -1) if rng.random() < ground else q for q in qa]
        rows += qa
        index += [b] * len(qa)
        idx.append(i), flips.append(flip)
    images = images_from_uint8(scenes["rgb"][idx])                         # (B_img, 3, S, S)
    flips = torch.tensor(flips)
    images[flips] = images[flips].flip(-1)
    tokens, ar, valid, targets = tok.encode_qa([p for p, _, _ in rows], [a for _, a, _ in rows])
    out = dict(images=images, tokens=tokens, ar=ar, valid=valid, targets=targets, image_index=torch.tensor(index),
               objects=torch.tensor([j for _, _, j in rows]))
    if aux is not None:
        lab = torch.from_numpy(aux[idx])                                   # (B_img, G, G)
        lab[flips] = lab[flips].flip(-1)
        out["aux"] = lab
    return out


def sample_packed(scenes: dict, tok, n_images: int, per_image: int, rng: np.random.Generator,
                  augment: bool = True):
    """A packed training batch: ``per_image`` questions about each of ``n_images`` images in one
    row each (they see the image and themselves only; see :meth:`Tokenizer.encode_packed`).

    Returns images (B, 3, S, S) and tokens, ar, valid, targets, segment, text_pos (B, T).
    """
    rows, idx, flips = [], [], []
    for _ in range(n_images):
        i, flip = int(rng.integers(len(scenes["seeds"]))), bool(augment and rng.random() < 0.5)
        rows.append(_pick_questions(scenes, i, tok, per_image, rng, flip)), idx.append(i), flips.append(flip)
    images = images_from_uint8(scenes["rgb"][idx])  # (B, 3, S, S)
    flips = torch.tensor(flips)
    images[flips] = images[flips].flip(-1)
    return (images, *tok.encode_packed(rows))


# ----------------------------------------------------------------------------- vocabulary
def default_texts() -> list[str]:
    """Every text the project's tokenizer must know: task instructions + stage-0 templates."""
    from ..sim import TASKS
    from .paraphrase import vocabulary_texts

    return [t.instruction for t in TASKS.values()] + template_texts() + vocabulary_texts()


def build_tokenizer(n_loc: int = N_LOC_BINS) -> Tokenizer:
    """The project's tokenizer (deterministic: the same vocabulary on every machine)."""
    return Tokenizer.build(default_texts(), n_loc)

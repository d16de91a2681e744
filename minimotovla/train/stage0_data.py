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

Every object of the world (cup and button included, though no demonstration
uses the cup) appears in the questions. Boxes come from the renderer's
segmentation, so "visible" means at least ``MIN_PIXELS`` pixels of the
render; objects on the table but hidden (e.g. behind the arm) are left out
of the questions rather than answered wrongly.

Seeds: training scenes ``TRAIN_SEED_START + i``, held-out scenes
``HELDOUT_SEED_START + i``; both far from the dataset seeds (below
``sim.EVAL_SEED_START`` = 1e6) and from the evaluation seeds (1e6 upwards,
a few thousand at most).

Rendered scenes are cached in ``outputs_root()/stage0/<preset>/<split>_<S>px.npz``.
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from ..model.tokenizer import N_LOC_BINS, Tokenizer, loc_token
from ..model.vlm import images_from_uint8
from ..presets import pick
from ..utils import atomic_path, outputs_root

TRAIN_SEED_START = 3_000_000    # stage-0 training scenes
HELDOUT_SEED_START = 3_500_000  # stage-0 held-out scenes (accuracy report)
MIN_PIXELS = 12                 # visible pixels (at the render size) for an object to count as present
KINDS = ("detect", "exists", "list")
KIND_WEIGHTS = (0.5, 0.3, 0.2)  # how often each question kind is drawn in training

# preset -> scenes, steps, images per batch, questions packed per image, learning rate
STAGE0 = {
    "tiny": dict(n_train=6, n_heldout=4, steps=3, batch=4, per_image=4, lr=1e-3),
    "smoke": dict(n_train=16, n_heldout=6, steps=10, batch=8, per_image=4, lr=1e-3),
    "classroom": dict(n_train=1000, n_heldout=100, steps=6000, batch=8, per_image=8, lr=1e-3),
}


def stage0_settings(preset: str | None = None) -> dict:
    return dict(pick(STAGE0, preset))


def object_names() -> list[str]:
    """Every object of the world, in the table's order (``sim.scene.OBJECTS``)."""
    from ..sim.scene import OBJECTS

    return list(OBJECTS)


def words(obj: str) -> str:
    """``red_cube`` -> ``red cube``."""
    return obj.replace("_", " ")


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


def render_scene(seed: int, render_size=(192, 192)) -> dict:
    """One scene: rgb (H, W, 3) uint8; per object: on the table, visible pixels, box (y0, x0, y1, x1)
    and projected centre (y, x), both in [0, 1] of the image."""
    from ..sim import build_world

    world = build_world(seed, image_size=render_size)
    obs = world.render()
    H, W = render_size
    names = object_names()
    boxes, pixels = np.zeros((len(names), 4), np.float32), np.zeros(len(names), np.int32)
    for i, mask in enumerate(_object_masks(world, obs["seg_body"]).values()):
        ys, xs = np.nonzero(mask)
        pixels[i] = len(ys)
        if len(ys):
            boxes[i] = [ys.min() / H, xs.min() / W, (ys.max() + 1) / H, (xs.max() + 1) / W]
    on_table = np.array([o in world.objects for o in names])
    uv, _ = world.project(np.stack([world.body_pose(o)[0] for o in names]))      # (O, 2) pixels (u, v)
    centres = np.stack([uv[:, 1] / H, uv[:, 0] / W], 1).astype(np.float32)      # (O, 2) (y, x) in [0, 1]
    world.close()
    return {"rgb": obs["rgb"], "on_table": on_table, "pixels": pixels, "boxes": boxes, "centres": centres}


def render_scenes(seeds, image_size: int, render_size=(192, 192), progress: bool = True) -> dict:
    """Render ``seeds`` and resize the images to the VLM input (as :func:`model.preprocess_image` does)."""
    from tqdm import tqdm

    out = {k: [] for k in ("rgb", "on_table", "pixels", "boxes", "centres")}
    for s in tqdm(list(seeds), desc="stage-0 scenes", disable=not progress, leave=False):
        scene = render_scene(int(s), render_size)
        for k in out:
            out[k].append(scene[k])
    rgb = images_from_uint8(np.stack(out["rgb"]))                                       # (N, 3, H, W)
    small = F.interpolate(rgb, size=(image_size, image_size), mode="bilinear", antialias=True, align_corners=False)
    out["rgb"] = (small.clamp(0, 1) * 255).round().byte().permute(0, 2, 3, 1).numpy()    # (N, S, S, 3)
    out = {k: np.stack(v) if k != "rgb" else v for k, v in out.items()}
    out["seeds"] = np.asarray(list(seeds), np.int64)
    out["render_size"] = np.asarray(render_size, np.int64)
    return out


def load_scenes(split: str, preset: str | None = None, image_size: int = 96, root=None,
                progress: bool = True) -> dict:
    """The cached scenes of ``split`` (``train`` or ``heldout``) for ``preset``, rendered if missing."""
    if split not in ("train", "heldout"):
        raise ValueError(f"split must be 'train' or 'heldout', got {split!r}")
    settings = stage0_settings(preset)
    n, start = (settings["n_train"], TRAIN_SEED_START) if split == "train" else \
        (settings["n_heldout"], HELDOUT_SEED_START)
    seeds = np.arange(start, start + n)
    path = (root or outputs_root()) / "stage0" / (preset or "default") / f"{split}_{image_size}px.npz"
    if path.exists():
        try:
            with np.load(path) as f:
                cached = {k: f[k] for k in f.files}
            if np.array_equal(cached["seeds"], seeds) and cached["rgb"].shape[1] == image_size:
                return cached
        except (OSError, ValueError, KeyError, EOFError):
            pass                                                  # corrupt or stale: render again
    scenes = render_scenes(seeds, image_size, progress=progress)
    with atomic_path(path) as tmp:
        np.savez_compressed(tmp, **scenes)
    return scenes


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


def sample_packed(scenes: dict, tok, n_images: int, per_image: int, rng: np.random.Generator,
                  augment: bool = True):
    """A packed training batch: ``per_image`` questions about each of ``n_images`` images in one
    row each (they see the image and themselves only; see :meth:`Tokenizer.encode_packed`).

    Returns images (B, 3, S, S) and tokens, ar, valid, targets, segment, text_pos (B, T).
    """
    rows, idx, flips = [], [], []
    for _ in range(n_images):
        i, flip = int(rng.integers(len(scenes["seeds"]))), bool(augment and rng.random() < 0.5)
        qs = questions(scenes, i, tok.n_loc, flip)
        w = np.array([KIND_WEIGHTS[KINDS.index(q[0])] / sum(q2[0] == q[0] for q2 in qs) for q in qs])
        pick_ = rng.choice(len(qs), size=min(per_image, int((w > 0).sum())), replace=False, p=w / w.sum())
        rows.append([(qs[k][1], qs[k][2]) for k in pick_]), idx.append(i), flips.append(flip)
    images = images_from_uint8(scenes["rgb"][idx])  # (B, 3, S, S)
    flips = torch.tensor(flips)
    images[flips] = images[flips].flip(-1)
    return (images, *tok.encode_packed(rows))


# ----------------------------------------------------------------------------- vocabulary
def default_texts() -> list[str]:
    """Every text the project's tokenizer must know: task instructions + stage-0 templates."""
    from ..sim import TASKS

    return [t.instruction for t in TASKS.values()] + template_texts()


def build_tokenizer(n_loc: int = N_LOC_BINS) -> Tokenizer:
    """The project's tokenizer (deterministic: the same vocabulary on every machine)."""
    return Tokenizer.build(default_texts(), n_loc)

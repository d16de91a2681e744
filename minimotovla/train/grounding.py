"""Boxes in the state: the stage-0 VLM says where the task's objects are, the Predictor reads numbers.

An extension, not the paper's method (docs/deviations.md, "Boxes in the state"). In MotoVLA the
Predictor must find the task's object by attending over the VLM's KV cache h; here the probes
showed that it reads the object's position far less precisely than stage 0 sees it
(docs/experiments.md). With ``Stage2Settings.boxes`` the frozen stage-0 VLM (the *detector*, a
copy kept in the stage-2 checkpoint) first answers ``detect <object>`` and ``detect <target>``
(greedy, PaliGemma's detection prompt), and the box centres join the proprioception::

    g_t   = [cy_obj, cx_obj, cy_target, cx_target]   in [0, 1] of the image (0.5 where a task has
            no target; an object not found keeps its last centre, 0.5 before the first)
    state = [normalise(q_{t-1}) ; (g_t - 0.5) / 0.25]                               (B, 7 + 4)

Everything else (the KV cache h, the flow, the chunk) is unchanged. Rollouts detect at every
decision. The training frames' g_t come from one of two sources (``Stage2Settings.box_labels``):

- ``simulator`` (default): the camera's projection of the object's and the target's true centres
  (pixel centres at +0.5, as the boxes' edges count them), the labels a detector is trained to give;
- ``detector``: the same detector's answers on the training frames (the first version).

Why the simulator's: a policy trained on the detector's own noisy answers learns to trust the boxes
less, and with 180 training scenes it memorises their errors; trained on true centres and run with
the detector it did better (docs/experiments.md, "Why the image policies fail").
"""
from __future__ import annotations

import math

import numpy as np
import torch

from ..sim import TASKS
from ..sim.boxes import CENTRE, N_BOX, SCALE, object_centres, task_box
from ..utils import BadInput
from .stage0_data import words
from .stage0_eval import greedy_answers, parse_box

LABELS = ("simulator", "detector")  # where the training frames' g_t come from (module docstring)
_BY_INSTRUCTION = {t.instruction: t for t in TASKS.values()}


def task_of(instruction: str):
    """The task an instruction names (the policy reads the instruction, never the simulator)."""
    if instruction not in _BY_INSTRUCTION:
        raise BadInput(f"boxes: no task has the instruction {instruction!r}")
    return _BY_INSTRUCTION[instruction]


GROUNDINGS = ("table", "words")  # how a policy learns which objects an instruction names (module docstring)


@torch.no_grad()
def ground_names(vlm, tok, images: torch.Tensor, instructions: list[str]) -> list[tuple]:
    """(object, target) body names each instruction names, as the VLM answers ``ground <instruction>``
    (``paraphrase.py``; greedy, cached): the policy's parser from the words alone. None where the answer
    names no object of the world (its boxes are then not found)."""
    from .paraphrase import parse_ground
    from .stage0_eval import GROUND_MAX_NEW

    index = torch.arange(len(instructions))
    ids = greedy_cached(vlm, tok, images, index, [f"ground {s}" for s in instructions], GROUND_MAX_NEW)
    return [parse_ground(tok.decode(a)) for a in ids]


@torch.no_grad()
def detect_centres(vlm, tok, images: torch.Tensor, instructions: list[str], cached: bool = False,
                   names: list[tuple] | None = None) -> np.ndarray:
    """(B, 4) box centres [cy, cx] of each instruction's object and target; NaN where none was
    found, 0.5 where the task has no target. ``images``: (B, 3, H, W) in [0, 1]. ``names``: the
    (object, target) of each row (``ground_names``: read from the words); None: the task table's
    (``task_of``, the exact instruction string).

    ``cached`` (rollouts, ``policy.ActionPolicy``): the same greedy answers by ``greedy_cached``, which
    encodes each image once for both questions and runs each question's prefix once, its KV cache
    serving every answer token. The sums run in another order, so a logit may differ in its last bits
    from the uncached decoding that training's ``box_labels="detector"`` uses (the default below)."""
    B = len(instructions)
    out = np.full((B, N_BOX), np.nan)
    prompts, where = [], []
    for b, instr in enumerate(instructions):
        pair = (task_of(instr).obj, task_of(instr).target) if names is None else names[b]
        for k, name in enumerate(pair):
            if name is None:                                           # no target: 0.5; no object: not found
                out[b, 2 * k:2 * k + 2] = CENTRE if k == 1 else np.nan
            else:
                prompts.append(f"detect {words(name)}")
                where.append((b, k))
    index = torch.tensor([b for b, _ in where], dtype=torch.long)
    if not prompts:
        answers = []
    elif cached:
        answers = greedy_cached(vlm, tok, images, index, prompts, max_new=4)
    else:
        answers = greedy_answers(vlm, tok, images[index], prompts, max_new=4)
    for (b, k), ids in zip(where, answers):
        box = parse_box(ids, tok)                                      # (y0, x0, y1, x1) or None
        if box is not None:
            out[b, 2 * k:2 * k + 2] = (box[0] + box[2]) / 2, (box[1] + box[3]) / 2
    return out


MIN_ROWS = 4  # a batch of fewer rows is computed as part of this many (see greedy_cached)


@torch.no_grad()
def greedy_cached(vlm, tok, images: torch.Tensor, image_index: torch.Tensor, prompts: list[str],
                  max_new: int) -> list[list[int]]:
    """Greedy answers (ids, without ``<eos>``) to ``prompts[r]`` about ``images[image_index[r]]``, as
    ``stage0_eval.greedy_answers`` gives them, with a KV cache.

    The SigLIP-like encoder runs once per image (both questions of a frame share its tokens); the
    questions are batched by prompt length, so no row carries padding; each batch runs its prefix
    (image + ``<bos> prompt <sep>``, bidirectional) once, and every answer token attends over the
    cached keys and values of the prefix and of the answer tokens before it (prefix-LM: the prefix
    never sees the answer, so the cache stays valid). The top layer computes the keys and values of
    every prefix token but the output of the last one only: the first answer token reads no other.

    Batch-invariant with a VLM that ``policy._batch_invariant`` prepared (as the policy's detector is):
    torch's CPU matrix multiply sums in another order for 1-3 rows than for 4 or more, so a batch of
    fewer than ``MIN_ROWS`` rows is filled up with copies of its last row (their answers dropped), and
    a question's answer does not depend on the questions beside it."""
    vision = vlm.encode_image(images)                                   # (n_img, P, Dv): once per frame
    encoded = {p: tok.encode_prefix([p]) for p in set(prompts)}          # prompt -> tokens, valid (1, T)
    by_length: dict[int, list[int]] = {}
    for r, p in enumerate(prompts):
        by_length.setdefault(encoded[p][0].shape[1], []).append(r)
    answers: list[list[int]] = [[] for _ in prompts]
    for rows in by_length.values():
        filled = rows + [rows[-1]] * max(0, MIN_ROWS - len(rows))
        tokens = torch.cat([encoded[prompts[r]][0] for r in filled])
        valid = torch.cat([encoded[prompts[r]][1] for r in filled])
        for r, ids in zip(rows, _decode(vlm, tok, vision, image_index[filled], tokens, valid, max_new)):
            answers[r] = ids
    return answers


def _decode(vlm, tok, vision, image_index, tokens, valid, max_new: int) -> list[list[int]]:
    """Greedy decoding of one batch of equal-length prompts (no padding) with a KV cache h."""
    from ..model.attention import attention_mask, mot_layer

    x, ar, valid = vlm.embed_sequence(None, tokens, None, valid, image_index, vision)   # (G, N, D)
    G, N = ar.shape
    (cos, sin), mask, kv = vlm.rotary(torch.arange(N, device=x.device).expand(G, -1)), attention_mask(ar, valid), []
    *lower, top = vlm.blocks
    for blk in lower:
        (x,), layer_kv = mot_layer([blk], [x], [(cos, sin)], mask)
        kv.append(layer_kv)
    # the top layer: keys and values of every prefix token (the cache), the output of the last one only
    _, k_pre, v_pre = top.qkv(x[:, :-1], cos[:, :-1], sin[:, :-1])
    (x,), (k, v) = mot_layer([top], [x[:, -1:]], [(cos[:, -1:], sin[:, -1:])], mask[:, -1:], past=(k_pre, v_pre))
    kv.append((torch.cat([k_pre, k], 2), torch.cat([v_pre, v], 2)))
    answers, done = [[] for _ in range(G)], [False] * G
    for s in range(max_new):
        nxt = (vlm.final_norm(x[:, -1]) @ vlm.embed.weight.T).argmax(-1)   # (G,): tied LM head
        for b in range(G):
            if not done[b]:
                done[b] = int(nxt[b]) == tok.eos_id
                if not done[b]:
                    answers[b].append(int(nxt[b]))
        if all(done) or s == max_new - 1:
            break
        x = vlm.embed(nxt[:, None]) * math.sqrt(vlm.cfg.width)              # (G, 1, D), Gemma's scale
        rope = vlm.rotary(torch.full((G, 1), N + s, device=x.device))        # the answer's s-th position
        seen = torch.ones(G, 1, N + s + 1, dtype=torch.bool, device=x.device)  # prefix, answer so far, itself
        for layer, blk in enumerate(vlm.blocks):
            past = kv[layer]
            (x,), (k, v) = mot_layer([blk], [x], [rope], seen, past=past)
            kv[layer] = (torch.cat([past[0], k], 2), torch.cat([past[1], v], 2))
    return answers


def fill_missing(g: np.ndarray, last: np.ndarray | None = None) -> np.ndarray:
    """Frames (T, 4) in time order: a missing centre keeps the last one found (``last`` before the
    first frame; 0.5 if none)."""
    g = np.array(g, dtype=np.float64)
    prev = np.full(N_BOX, CENTRE) if last is None else np.asarray(last, np.float64)
    for t in range(len(g)):
        g[t] = np.where(np.isnan(g[t]), prev, g[t])
        prev = g[t]
    return g


def episode_centres(vlm, tok, frames_uint8: np.ndarray, instruction: str, batch: int = 64) -> np.ndarray:
    """g_t of every frame of one episode (T, H, W, 3) uint8, missing ones filled: (T, 4)."""
    from ..model.vlm import images_from_uint8

    parts = [detect_centres(vlm, tok, images_from_uint8(frames_uint8[s:s + batch]),
                            [instruction] * len(frames_uint8[s:s + batch])) for s in range(0, len(frames_uint8), batch)]
    return fill_missing(np.concatenate(parts))


def normalise(g) -> torch.Tensor:
    """(B, 4) centres -> the state's extra part, float32."""
    return (torch.as_tensor(np.asarray(g), dtype=torch.float32) - CENTRE) / SCALE


def projected_centres(ep) -> np.ndarray:
    """g_t of every frame of a recorded episode from the simulator (module docstring): (T, 4)."""
    return task_box(object_centres(ep.body_names, ep.body_pos, ep.K, ep.T_world_cam, ep.rgb.shape[1:3]), ep.task)


def world_centres(world, H: int, W: int) -> np.ndarray:
    """g of a live world's task, as ``projected_centres`` labels a recorded frame: (1, 4). Only the
    evaluator's ``--boxes-from simulator`` reads it (a policy's ceiling with perfect boxes)."""
    task, g = world.task, np.full((1, N_BOX), CENTRE)
    for k, name in enumerate((task.obj, task.target)):
        if name is not None:
            uv, _ = world.project(world.body_pose(name)[0][None])                # (1, 2) (u, v)
            g[0, 2 * k], g[0, 2 * k + 1] = (uv[0, 1] + 0.5) / H, (uv[0, 0] + 0.5) / W
    return g


def simulator_centres(ds, progress: bool = False) -> list[np.ndarray]:
    """g of every labeled episode of a stage-2 dataset from the simulator: list of (T, 4), as
    :func:`projected_centres` labels them, from the bodies and the camera alone (no image decompressed)."""
    from tqdm import tqdm

    from ..datasets.episode import load_scene

    out = []
    for p, seed in tqdm(list(zip(ds.paths, ds.seeds)), desc="true box centres", disable=not progress):
        sc = load_scene(p, seed)
        centres = object_centres(sc["body_names"], sc["body_pos"], sc["K"], sc["T_world_cam"], sc["image_size"])
        out.append(task_box(centres, sc["task"]))                                  # (T, 4)
    return out


def dataset_centres(vlm, tok, ds, progress: bool = False) -> list[np.ndarray]:
    """g of every labeled episode of a stage-2 dataset (its frames at the VLM's size): list of (T, 4)."""
    from tqdm import tqdm

    vlm.eval()
    return [episode_centres(vlm, tok, ds.frames.get(ds.paths[e], ds.seeds[e]), ds.instructions[e])
            for e in tqdm(range(len(ds.paths)), desc="boxes of the labeled frames", disable=not progress)]

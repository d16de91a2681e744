"""A trained stage-2 checkpoint as a policy the evaluator can run (``evaluate/``).

At every decision the policy sees the rendered frame I_t, the instruction l and the
proprioception q_{t-1}, samples a chunk of c normalised actions by 10 Euler steps of the
flow (the VLM runs once per decision; its KV cache h serves every step, ``model/motovla.py``),
and returns the chunk in metres / radians / closedness (``Stage2Stats.decode_actions``).
The noise of each decision comes from a generator seeded by the episode seed, so a rollout
is a deterministic function of (checkpoint, task, seed).

Many worlds at once (``evaluate/batched.py``): ``act_many`` answers every live world in one
batch, the detector's questions and the sampler's prefix and Euler steps, and gives each world
the chunk, bit for bit, that ``act`` gives it alone (``ActionPolicy``, ``_batch_invariant``).

``act="expected"`` executes the model's expected chunk instead of a sample: the clean estimate
at tau = 0 (``MotoVLA.expected``, ``flow.clean_estimate``; one Predictor pass, averaged over
``EXPECTED_NOISES`` noises), the network's own estimate of E[a | o]. pi0 executes samples; which
of the two a policy here executes is a setting to choose on validation seeds (docs/deviations.md).

A policy trained with boxes in the state (``grounding.py``) detects them with its stage-0 detector at every
decision; ``boxes_from="simulator"`` gives it the camera's projection of the true centres instead (read from
the simulator, never the policy's own eyes): a diagnostic, the policy's ceiling with perfect boxes. Which
objects to detect: the task table's for the exact instruction (``grounding_from="table"``), or what the
detector reads from the words at the episode's first decision (``"words"``, ``paraphrase.py``: any phrasing).
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from typing import NamedTuple

import numpy as np
import torch
import torch.nn.functional as F

from ..datasets.stage2 import Stage2Stats
from ..model.vlm import VisionEncoder, images_from_uint8
from ..utils import BadInput
from . import grounding
from .runs import load_run, model_from_run, tokens_for

SAMPLE_STEPS = 10  # Euler steps of the flow per decision (pi0: 10)
ACTS = ("sample", "expected")  # what a decision executes: a sampled chunk (pi0) or the model's expected chunk
BOXES_FROM = ("detector", "simulator")  # where a boxes policy's g_t comes from at rollout (module docstring)
EXPECTED_NOISES = 4  # act="expected": noises the clean estimate is averaged over


@dataclass
class Episode:
    """What one episode of an :class:`ActionPolicy` carries from decision to decision."""

    gen: torch.Generator  # the episode's noise, seeded by its scene seed: decision k draws the k-th noise
    last_boxes: np.ndarray | None = None  # the last g_t (4,) detected: a centre not found keeps it
    names: tuple | None = None  # grounding "words": the (object, target) the VLM read from the instruction,
                                # asked at the episode's first decision


class _Inputs(NamedTuple):
    """One world's part of a batched decision."""

    world: int  # its index among the observations
    image: torch.Tensor  # (1, 3, H, W) in [0, 1]
    tokens: torch.Tensor  # (1, T) <bos> instruction <sep>
    valid: torch.Tensor  # (1, T)
    q: torch.Tensor  # (1, 7) normalised proprioception


class ActionPolicy:
    """``reset(world, seed)`` then ``act(obs) -> (c, 7)`` actions (the evaluator's Policy interface), or
    many worlds at once: ``new_episode(world, seed)`` per world, then ``act_many(observations, episodes)``.

    ``act`` is ``act_many`` with one world, and a world's chunk is the same whatever worlds share its
    batch: its noise comes from its own generator, its rows carry no padding (worlds are batched by
    instruction length), and the kernels that compute a row differently with the rows around it are
    given fixed shapes (``_batch_invariant``)."""

    def __init__(self, path, weights: str = "best", steps: int = SAMPLE_STEPS, device="cpu", act: str = "sample",
                 boxes_from: str = "detector", grounding_from: str = "table"):
        if act not in ACTS:
            raise BadInput(f"act must be one of {ACTS}, got {act!r}")
        if boxes_from not in BOXES_FROM:
            raise BadInput(f"boxes_from must be one of {BOXES_FROM}, got {boxes_from!r}")
        if grounding_from not in grounding.GROUNDINGS:
            raise BadInput(f"grounding must be one of {grounding.GROUNDINGS}, got {grounding_from!r}")
        self.act_mode, self.boxes_from, self.grounding = act, boxes_from, grounding_from
        ckpt = load_run(path)
        if ckpt["stage"] != 2 or "actions" not in ckpt["io"]:
            raise BadInput(f"checkpoint {path} is a stage-{ckpt['stage']} model trained for {'/'.join(ckpt['io'])}, "
                           f"not a policy: evaluate a stage-2 checkpoint (stage2.pt)")
        self.model, self.tok = model_from_run(ckpt, path, weights)
        self.model.eval().to(device)
        _batch_invariant(self.model)
        self.stats, self.device, self.steps = Stage2Stats.from_dict(ckpt["stats"]), device, int(steps)
        self.name = ckpt.get("display", ckpt["variant"])
        self.variant, self.path = ckpt["variant"], str(path)
        self.used_seeds = {int(s) for d in ckpt["data"].values() for s in d.get("seeds", [])}
        self._cache = {}
        self.detector = _detector(ckpt, path) if ckpt["settings"].get("boxes") else None
        if self.detector is not None:
            _batch_invariant(self.detector)
        if boxes_from == "simulator" and self.detector is None:
            raise BadInput(f"checkpoint {path} was trained without boxes: boxes_from applies to a boxes policy only")
        if grounding_from == "words" and (self.detector is None or boxes_from == "simulator"):
            raise BadInput(f"grounding from the words applies to a policy with boxes from its detector ({path})")
        self.episode = self.new_episode(None, 0)

    def new_episode(self, world, seed: int) -> Episode:
        """The state of a new episode in scene ``seed``."""
        return Episode(torch.Generator().manual_seed(int(seed)))

    def reset(self, world, seed: int) -> None:
        self.episode = self.new_episode(world, seed)

    @property
    def last_boxes(self) -> np.ndarray | None:
        """The last g_t detected in the episode ``reset`` started."""
        return self.episode.last_boxes

    def check_tasks(self, tasks) -> None:
        """BadInput, before any rollout, if the vocabulary lacks a word of one of ``tasks``' instructions (each
        episode would fail on it)."""
        from ..sim.tasks import get_task

        for t in tasks:
            try:
                tokens_for(self.tok, [get_task(t).instruction])
            except BadInput as exc:
                raise BadInput(f"checkpoint {self.path} cannot read task {t}: {exc}") from None

    def _tokens(self, instruction: str):
        if instruction not in self._cache:
            self._cache[instruction] = tokens_for(self.tok, [instruction])
        return self._cache[instruction]

    def act(self, obs: dict) -> np.ndarray:
        (chunk,) = self.act_many([obs], [self.episode])
        if isinstance(chunk, Exception):
            raise chunk
        return chunk

    @torch.inference_mode()
    def act_many(self, observations: list, episodes: list) -> list:
        """One chunk (c, 7) per observation, all worlds in one batch: the detector's questions, then the
        VLM prefix and the 10 Euler steps of every world of the same instruction length together. A world
        whose observation is refused (an unknown instruction, a bad image) gets the exception instead."""
        out: list = [None] * len(observations)
        rows: list[_Inputs] = []
        for i, obs in enumerate(observations):
            try:
                rows.append(self._inputs(i, obs))
            except Exception as exc:  # noqa: BLE001 -- fails that world's episode only (evaluate/batched.py)
                out[i] = exc
        if not rows:
            return out
        n = EXPECTED_NOISES if self.act_mode == "expected" else 1
        c, a_dim = self.model.cfg.predictor.chunk, self.model.cfg.predictor.action_dim
        noise = [torch.randn(n, c, a_dim, generator=episodes[r.world].gen) for r in rows]     # (n, c, 7) each
        states = [r.q for r in rows]                                                          # (1, 7) each
        images = self._resized([r.image for r in rows])                                      # (B, 3, S, S)
        if self.detector is not None:                                         # (1, 7 + 4): train/grounding.py
            g = self._boxes([observations[r.world] for r in rows], [episodes[r.world] for r in rows], images)
            states = [torch.cat([s, grounding.normalise(gi[None])], 1) for s, gi in zip(states, g)]
        groups: dict[int, list[int]] = {}
        for j, r in enumerate(rows):
            groups.setdefault(r.tokens.shape[1], []).append(j)         # instruction length -> rows (no padding)
        for members in groups.values():
            x = self._chunks(images[members], [rows[j] for j in members], [states[j] for j in members],
                             [noise[j] for j in members])
            for j, xj in zip(members, x):
                out[rows[j].world] = self.stats.decode_actions(xj.cpu().double()).numpy()     # (c, 7)
        return out

    def _inputs(self, i: int, obs: dict) -> _Inputs:
        image = images_from_uint8(np.asarray(obs["image"])[None])                            # (1, 3, H, W)
        tokens, valid = self._tokens(obs["instruction"])
        if self.detector is not None and self.grounding == "table":
            grounding.task_of(obs["instruction"])                       # a boxes policy must know the objects
        q = self.stats.q.normalize(torch.as_tensor(np.asarray(obs["q"], np.float32))[None])  # (1, 7)
        return _Inputs(i, image, tokens, valid, q)

    def _resized(self, images: list) -> torch.Tensor:
        """The worlds' frames (1, 3, H, W) each, resized once to the ViT's input size as ``vlm.preprocess_image``
        resizes them (the same call, image by image the same result), so that the detector and the VLM
        prefix, which both see the frame, need not resize it again: (B, 3, S, S) in [0, 1]."""
        size = self.model.cfg.vlm.vision.image_size
        if self.detector is not None and self.detector.cfg.vision.image_size != size:
            return torch.cat(images)                                    # two sizes: each tower resizes its own
        x = torch.cat(images)
        if x.shape[-2:] == (size, size):
            return x
        return F.interpolate(x, size=(size, size), mode="bilinear", antialias=True, align_corners=False)

    def _chunks(self, image: torch.Tensor, rows: list, states: list, noise: list) -> list:
        """Normalised chunks (c, 7) of worlds whose instructions have the same length, in one batch."""
        image = image.to(self.device)
        tokens = torch.cat([r.tokens for r in rows]).to(self.device)
        valid = torch.cat([r.valid for r in rows]).to(self.device)
        state = torch.cat(states).to(self.device)
        if self.act_mode == "expected":                                 # EXPECTED_NOISES rows per world
            rep = [a.repeat_interleave(EXPECTED_NOISES, 0) for a in (image, tokens, valid, state)]
            x = self.model.expected(*rep, torch.cat(noise).to(self.device), "actions")
            return [x[k * EXPECTED_NOISES:(k + 1) * EXPECTED_NOISES].mean(0) for k in range(len(rows))]
        x = self.model.sample(image, tokens, valid, state, io="actions", steps=self.steps,
                              noise=torch.cat(noise).to(self.device))                    # (B, c, 7)
        return list(x)

    def _boxes(self, observations: list, episodes: list, images: torch.Tensor) -> np.ndarray:
        """g_t (B, 4): detected (a missing centre keeps the episode's last one), or the simulator's."""
        if self.boxes_from == "simulator":
            return np.concatenate([grounding.world_centres(o["world"], *np.asarray(o["image"]).shape[:2])
                                   for o in observations])
        instructions = [o["instruction"] for o in observations]
        names = None
        if self.grounding == "words":                                   # read once per episode, from its words
            new = [j for j, ep in enumerate(episodes) if ep.names is None]
            if new:
                read = grounding.ground_names(self.detector, self.tok, images[new], [instructions[j] for j in new])
                for j, pair in zip(new, read):
                    episodes[j].names = pair
            names = [ep.names for ep in episodes]
        found = grounding.detect_centres(self.detector, self.tok, images, instructions,
                                         True, names)                   # cached (positional: tests wrap it)
        g = np.stack([grounding.fill_missing(f[None], ep.last_boxes)[0] for f, ep in zip(found, episodes)])
        for ep, gi in zip(episodes, g):
            ep.last_boxes = gi
        return g


VISION_BATCH = 4  # the SigLIP-like encoder sees its images in batches of exactly this many (see _batch_invariant)


def _batch_invariant(module: torch.nn.Module) -> None:
    """Make a world's numbers independent of the worlds batched beside it, bit for bit (``ActionPolicy``).

    Two of torch's CPU kernels compute a row differently with the batch around it: the matrix multiply
    takes another kernel (another order of sums) for 1-3 rows than for 4 or more, and oneDNN's
    convolutions (the ResNet stem) choose their algorithm by the number of images. So every Linear
    computes fewer than ``grounding.MIN_ROWS`` rows as part of that many (zero rows added, their outputs
    dropped), and every vision encoder runs on batches of exactly ``VISION_BATCH`` images (the last one
    filled up with blank images); with a fixed batch size, an image's features do not depend on its
    place in the batch. Batches of 4 are also the fastest: the classroom encoder took 1.8-2.5 ms per
    image in batches of 4, 2.3-2.8 in 8, 3.5-3.8 in 16 and 2.9-4.3 one by one (2 repeats, 16 images,
    1 thread, 2-core AMD EPYC, 2026-12-21)."""
    for m in module.modules():
        if isinstance(m, torch.nn.Linear):
            m.forward = partial(_linear_min_rows, m)
        elif isinstance(m, VisionEncoder):
            m.forward = partial(_vision_in_batches, m, type(m).forward)


def _vision_in_batches(encoder, forward, x: torch.Tensor) -> torch.Tensor:
    n = len(x)
    if n % VISION_BATCH:
        x = torch.cat([x, x.new_zeros(VISION_BATCH - n % VISION_BATCH, *x.shape[1:])])
    return torch.cat([forward(encoder, x[i:i + VISION_BATCH]) for i in range(0, len(x), VISION_BATCH)])[:n]


def _linear_min_rows(layer: torch.nn.Linear, x: torch.Tensor) -> torch.Tensor:
    rows = x.numel() // x.shape[-1] if x.ndim else 0
    if rows == 0 or rows >= grounding.MIN_ROWS:
        return F.linear(x, layer.weight, layer.bias)
    flat = x.reshape(rows, x.shape[-1])
    filled = torch.cat([flat, flat.new_zeros(grounding.MIN_ROWS - rows, flat.shape[1])])
    return F.linear(filled, layer.weight, layer.bias)[:rows].reshape(*x.shape[:-1], layer.out_features)


def _detector(ckpt: dict, path):
    """The frozen stage-0 VLM a boxes run detects with (kept in its checkpoint)."""
    from ..model.vlm import VLM
    from .checkpoint import build_model, check_config, check_state_dict

    if "detector" not in ckpt or "detector_config" not in ckpt:
        raise BadInput(f"checkpoint {path} was trained with boxes but holds no detector")
    cfg = check_config(ckpt["detector_config"], path)
    return build_model(lambda: VLM(cfg.vlm), check_state_dict(ckpt["detector"], path, "detector"), path,
                       "detector").eval()


def load_policy(path, weights: str = "best", steps: int = SAMPLE_STEPS, device="cpu", act: str = "sample",
                noise_mm: float | None = None, boxes_from: str = "detector", grounding_from: str = "table"):
    """The policy of a stage-2 checkpoint (or of a privileged one, ``train/privileged.py``);
    a stage-1 (points) or stage-0 checkpoint is refused. ``act``: "sample" or "expected" (module docstring);
    ``noise_mm``: a privileged policy's position error (``PrivilegedPolicy``), refused for any other;
    ``boxes_from``: "detector" or "simulator", a boxes policy's g_t at rollout (module docstring);
    ``grounding_from``: "table" (the exact instruction looked up in the task table) or "words" (the detector
    reads the object and target from the instruction, ``grounding.ground_names``)."""
    if weights not in ("best", "final"):
        raise BadInput(f"weights must be 'best' or 'final', got {weights!r}")
    if act not in ACTS:
        raise BadInput(f"act must be one of {ACTS}, got {act!r}")
    if _is_privileged(path):
        if boxes_from != "detector" or grounding_from != "table":
            raise BadInput(f"{path}: boxes_from and grounding apply to a policy trained with boxes (a privileged one "
                           "reads positions)")
        from .privileged import PrivilegedPolicy

        return PrivilegedPolicy(path, steps, noise_mm or 0.0)
    if noise_mm is not None:
        raise BadInput(f"{path}: a position error applies to a privileged policy only (it reads no positions)")
    return ActionPolicy(path, weights, steps, device, act, boxes_from, grounding_from)


def _is_privileged(path) -> bool:
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True, mmap=True)   # mapped: read only its keys
    except Exception:  # noqa: BLE001 -- load_run below gives the clear error for a corrupt file
        return False
    return isinstance(ckpt, dict) and ckpt.get("policy_kind") == "privileged"

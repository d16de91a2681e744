"""A trained stage-2 checkpoint as a policy the evaluator can run (``evaluate/``).

At every decision the policy sees the rendered frame I_t, the instruction l and the
proprioception q_{t-1}, samples a chunk of c normalised actions by 10 Euler steps of the
flow (the VLM runs once per decision; its KV cache h serves every step, ``model/motovla.py``),
and returns the chunk in metres / radians / closedness (``Stage2Stats.decode_actions``).
The noise of each decision comes from a generator seeded by the episode seed, so a rollout
is a deterministic function of (checkpoint, task, seed).

``act="expected"`` executes the model's expected chunk instead of a sample: the clean estimate
at tau = 0 (``MotoVLA.expected``, ``flow.clean_estimate``; one Predictor pass, averaged over
``EXPECTED_NOISES`` noises), the network's own estimate of E[a | o]. pi0 executes samples; which
of the two a policy here executes is a setting to choose on validation seeds (docs/deviations.md).

A policy trained with boxes in the state (``grounding.py``) detects them with its stage-0 detector at every
decision; ``boxes_from="simulator"`` gives it the camera's projection of the true centres instead (read from
the simulator, never the policy's own eyes): a diagnostic, the policy's ceiling with perfect boxes.
"""
from __future__ import annotations

import numpy as np
import torch

from ..datasets.stage2 import Stage2Stats
from ..model.vlm import images_from_uint8
from ..utils import BadInput
from . import grounding
from .runs import load_run, model_from_run, tokens_for

SAMPLE_STEPS = 10  # Euler steps of the flow per decision (pi0: 10)
ACTS = ("sample", "expected")  # what a decision executes: a sampled chunk (pi0) or the model's expected chunk
BOXES_FROM = ("detector", "simulator")  # where a boxes policy's g_t comes from at rollout (module docstring)
EXPECTED_NOISES = 4  # act="expected": noises the clean estimate is averaged over


class ActionPolicy:
    """``reset(world, seed)`` then ``act(obs) -> (c, 7)`` actions (the evaluator's Policy interface)."""

    def __init__(self, path, weights: str = "best", steps: int = SAMPLE_STEPS, device="cpu", act: str = "sample",
                 boxes_from: str = "detector"):
        if act not in ACTS:
            raise BadInput(f"act must be one of {ACTS}, got {act!r}")
        if boxes_from not in BOXES_FROM:
            raise BadInput(f"boxes_from must be one of {BOXES_FROM}, got {boxes_from!r}")
        self.act_mode, self.boxes_from = act, boxes_from
        ckpt = load_run(path)
        if ckpt["stage"] != 2 or "actions" not in ckpt["io"]:
            raise BadInput(f"checkpoint {path} is a stage-{ckpt['stage']} model trained for {'/'.join(ckpt['io'])}, "
                           f"not a policy: evaluate a stage-2 checkpoint (stage2.pt)")
        self.model, self.tok = model_from_run(ckpt, path, weights)
        self.model.eval().to(device)
        self.stats, self.device, self.steps = Stage2Stats.from_dict(ckpt["stats"]), device, int(steps)
        self.name = ckpt.get("display", ckpt["variant"])
        self.variant, self.path = ckpt["variant"], str(path)
        self.used_seeds = {int(s) for d in ckpt["data"].values() for s in d.get("seeds", [])}
        self._cache, self.gen = {}, torch.Generator().manual_seed(0)
        self.detector = _detector(ckpt, path) if ckpt["settings"].get("boxes") else None
        if boxes_from == "simulator" and self.detector is None:
            raise BadInput(f"checkpoint {path} was trained without boxes: boxes_from applies to a boxes policy only")
        self.last_boxes = None

    def reset(self, world, seed: int) -> None:
        self.gen = torch.Generator().manual_seed(int(seed))
        self.last_boxes = None

    def _tokens(self, instruction: str):
        if instruction not in self._cache:
            self._cache[instruction] = tokens_for(self.tok, [instruction])
        return self._cache[instruction]

    @torch.no_grad()
    def act(self, obs: dict) -> np.ndarray:
        image = images_from_uint8(np.asarray(obs["image"])[None]).to(self.device)      # (1, 3, H, W)
        tokens, valid = self._tokens(obs["instruction"])
        state = self.stats.q.normalize(torch.as_tensor(np.asarray(obs["q"], np.float32))[None])  # (1, 7)
        if self.detector is not None:                                        # (1, 7 + 4): train/grounding.py
            state = torch.cat([state, grounding.normalise(self._boxes(obs, image))], 1)
        c = self.model.cfg.predictor.chunk
        args = (image, tokens.to(self.device), valid.to(self.device), state.to(self.device))
        if self.act_mode == "expected":
            noise = torch.randn(EXPECTED_NOISES, c, self.model.cfg.predictor.action_dim, generator=self.gen)
            rep = [a.expand(EXPECTED_NOISES, *a.shape[1:]) for a in args]
            x = self.model.expected(*rep, noise.to(self.device), "actions").mean(0, keepdim=True)  # (1, c, 7)
        else:
            noise = torch.randn(1, c, self.model.cfg.predictor.action_dim, generator=self.gen)
            x = self.model.sample(*args, io="actions", steps=self.steps, noise=noise.to(self.device))  # (1, c, 7)
        return self.stats.decode_actions(x[0].cpu().double()).numpy()                     # (c, 7)

    def _boxes(self, obs: dict, image: torch.Tensor) -> np.ndarray:
        """g_t (1, 4): detected (a missing centre keeps the last one), or the simulator's (module docstring)."""
        if self.boxes_from == "simulator":
            return grounding.world_centres(obs["world"], *np.asarray(obs["image"]).shape[:2])
        g = grounding.fill_missing(grounding.detect_centres(self.detector, self.tok, image, [obs["instruction"]]),
                                   self.last_boxes)
        self.last_boxes = g[-1]
        return g


def _detector(ckpt: dict, path):
    """The frozen stage-0 VLM a boxes run detects with (kept in its checkpoint)."""
    from ..model.config import ModelConfig
    from ..model.vlm import VLM

    try:
        vlm = VLM(ModelConfig.from_dict(ckpt["detector_config"]).vlm)
        vlm.load_state_dict(ckpt["detector"])
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        raise BadInput(f"checkpoint {path} was trained with boxes but its detector is missing or damaged ({exc})") from exc
    return vlm.eval()


def load_policy(path, weights: str = "best", steps: int = SAMPLE_STEPS, device="cpu", act: str = "sample",
                noise_mm: float | None = None, boxes_from: str = "detector"):
    """The policy of a stage-2 checkpoint (or of a privileged one, ``train/privileged.py``);
    a stage-1 (points) or stage-0 checkpoint is refused. ``act``: "sample" or "expected" (module docstring);
    ``noise_mm``: a privileged policy's position error (``PrivilegedPolicy``), refused for any other;
    ``boxes_from``: "detector" or "simulator", a boxes policy's g_t at rollout (module docstring)."""
    if weights not in ("best", "final"):
        raise BadInput(f"weights must be 'best' or 'final', got {weights!r}")
    if act not in ACTS:
        raise BadInput(f"act must be one of {ACTS}, got {act!r}")
    if _is_privileged(path):
        if boxes_from != "detector":
            raise BadInput(f"{path}: boxes_from applies to a policy trained with boxes (a privileged one reads positions)")
        from .privileged import PrivilegedPolicy

        return PrivilegedPolicy(path, steps, noise_mm or 0.0)
    if noise_mm is not None:
        raise BadInput(f"{path}: a position error applies to a privileged policy only (it reads no positions)")
    return ActionPolicy(path, weights, steps, device, act, boxes_from)


def _is_privileged(path) -> bool:
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception:  # noqa: BLE001 -- load_run below gives the clear error for a corrupt file
        return False
    return isinstance(ckpt, dict) and ckpt.get("policy_kind") == "privileged"

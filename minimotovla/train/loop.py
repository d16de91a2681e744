"""The training loop stages 1 and 2 share: schedule, seeded batches, validation, checkpoints,
resume, DistributedDataParallel and the loss-curve picture.

**Hyperparameters from the paper** (pi0's recipe): AdamW with weight decay 0, linear warm-up
then a constant learning rate, gradient clipping at 1.0, flow-matching time tau ~ Beta
(``flow.sample_tau``). ``LoopSettings.decay = "cosine"`` instead decays the rate to 10 % of
its peak by the last step (the long setting of stage 2, docs/experiments.md). Sizes and step
counts are scaled to a 2-core CPU (docs/deviations.md).

**Everything random is a function of (seed, step, sample)**: the samples of step s are drawn
by ``np.random.default_rng([seed, s])``, and the noise eps and time tau of global sample i
of step s by a torch generator seeded with ``[seed, s, i // 64]`` (:func:`sample_noise`). So

- ``--resume`` continues exactly: the weights after stopping at step k and resuming equal
  the weights of a run that never stopped (``tests/test_train.py``);
- under ``torchrun --nproc_per_node N`` every rank draws the same global batch, keeps its
  own slice of it (:meth:`Dist.shard`) and reads only those samples' images; each sample
  weighs 1/B in the loss, so DDP's gradient average equals the one-process gradient of the
  same global batch (up to float summation order).

**Validation** (memorisation of training scenes is the failure to fight here): every
``val_every`` steps the loss on fixed samples of the validation episodes (fixed noise) is
computed; the weights with the lowest validation loss are kept as ``best`` in the
checkpoint, and policies use them (early stopping by selection). ``keep="final"`` keeps the
last validated weights as ``best`` instead (chosen where closed-loop success said so,
``train/stage2.py``); the validation loss is still recorded.
"""
from __future__ import annotations

import copy
import os
import time
import warnings
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path

import numpy as np
import torch

from ..utils import BadInput, atomic_path

CKPT_EVERY = 200     # optimiser steps between resumable checkpoints (and at the end) ...
CKPT_SECONDS = 60.0  # ... and at least this many seconds of training between two (a save stops every process)


@dataclass(frozen=True)
class LoopSettings:
    steps: int            # optimiser steps
    batch: int            # global batch (split over DDP ranks)
    lr: float             # peak (constant after warm-up) learning rate
    warmup: int           # linear warm-up steps
    val_every: int        # steps between validation losses (and at the last step)
    val_samples: int      # validation samples (fixed, with fixed noise) per validation
    clip: float = 1.0     # gradient-norm clip (paper: 1.0)
    weight_decay: float = 0.0  # AdamW weight decay (paper: 0)
    decay: str = "constant"    # after warm-up: "constant" (paper) or "cosine" (down to 10 % at the last step)
    precision: str = "fp32"    # the training pass: "fp32", or "bf16" (autocast: matmuls in bfloat16, weights,
                               # optimiser and validation in float32; :func:`autocast`)

    def to_dict(self) -> dict:
        return asdict(self)


DECAYS = ("constant", "cosine")
PRECISIONS = ("fp32", "bf16")


def autocast(precision: str, device):
    """The context a training pass of ``precision`` runs in: nothing for "fp32"; for "bf16" torch's
    autocast, which runs matmuls (and attention's) in bfloat16 and keeps reductions such as softmax and
    the loss in float32, while the weights and AdamW stay float32 (mixed precision, as pi0 trains).
    On this project's CPUs (AVX-512 BF16) a bfloat16 matmul runs about 2.5x the float32 rate."""
    if precision not in PRECISIONS:
        raise BadInput(f"precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
    return torch.autocast(torch.device(device).type, dtype=torch.bfloat16, enabled=precision == "bf16")


def storage_dtype(precision: str) -> torch.dtype:
    """The dtype a prefix cache is kept in for ``precision``: bfloat16 under "bf16" (autocast would round
    h to it anyway; half the memory), else float32."""
    return torch.bfloat16 if precision == "bf16" else torch.float32
KEEPS = ("best", "final")  # fit(keep=): the weights saved as "best" (lowest validation loss) or the last ones


def with_overrides(st, **overrides):
    """``st`` (``Stage1Settings``, ``Stage2Settings``) with every override that is not None: a field of its
    own, of its ``loop`` (:class:`LoopSettings`: ``steps``, ``batch``, ``lr``, ``decay``, ...) or ``shift``
    (``st.augment.shift``, the largest random image shift in pixels). An unknown name is a TypeError.
    ``freeze_vlm=False`` also turns the prefix cache off and the precision to float32 unless they are given;
    ``boxes=False`` (stage 2) starts from a stage 1 without box centres unless ``stage1_boxes`` is given."""
    given = {k: v for k, v in overrides.items() if v is not None}
    if given.get("freeze_vlm") is False:                    # a VLM that trains has no cache to keep, and its
        given.setdefault("cache_copies", 0)                 # joint pass runs in float32 (bf16 attention's
        given.setdefault("precision", "fp32")               # backward is slow on a CPU)
    if given.get("boxes") is False and any(f.name == "stage1_boxes" for f in fields(st)):
        given.setdefault("stage1_boxes", False)             # a state without boxes: a stage 1 that read none
    own = {f.name for f in fields(st)} - {"loop", "augment"}
    loop = {f.name for f in fields(LoopSettings)}
    unknown = sorted(set(given) - own - loop - {"shift"})
    if unknown:
        raise TypeError(f"{type(st).__name__} has no setting {', '.join(unknown)}")
    augment = replace(st.augment, shift=int(given["shift"])) if "shift" in given else st.augment
    return replace(st, loop=replace(st.loop, **{k: v for k, v in given.items() if k in loop}), augment=augment,
                   **{k: v for k, v in given.items() if k in own})
def lr_at(step: int, lr: float, warmup: int, steps: int = 0, decay: str = "constant") -> float:
    """Linear warm-up over ``warmup`` steps, then constant (the paper's schedule), or with
    ``decay="cosine"``: lr * (0.1 + 0.9 * (1 + cos(pi * f)) / 2), f = (step - warmup) / (steps - 1 - warmup),
    so the last of ``steps`` steps runs at 10 % of ``lr``."""
    if decay not in DECAYS:
        raise BadInput(f"decay must be one of {', '.join(DECAYS)}, got {decay!r}")
    if step < warmup or decay == "constant":
        return lr * min(1.0, (step + 1) / max(1, warmup))
    f = min(1.0, (step - warmup) / max(1, steps - 1 - warmup))
    return float(lr * (0.1 + 0.45 * (1 + np.cos(np.pi * f))))


def step_rng(seed: int, step: int) -> np.random.Generator:
    """The sample-drawing generator of one step (the same on every rank)."""
    return np.random.default_rng([int(seed), int(step)])


NOISE_BLOCK = 64  # global sample ids drawn together: ids k*64 .. k*64+63 of a step share one generator


def sample_noise(ids, elem_shape, seed: int, step: int) -> tuple[torch.Tensor, torch.Tensor]:
    """eps (B, *elem_shape) ~ N(0, I) and tau (B,) ~ the pi0 Beta of the global sample ids ``ids``.

    Sample i of step s takes row i % 64 of a block of 64 draws made by one generator seeded with
    ``[seed, s, i // 64]``: a function of (seed, step, i) alone, whatever the batch size or the rank's
    share, and one generator per 64 samples instead of one per sample."""
    from .. import flow

    ids = np.asarray(list(ids), dtype=np.int64)
    eps = torch.empty((len(ids), *elem_shape))
    tau = torch.empty(len(ids))
    for block in np.unique(ids // NOISE_BLOCK):
        g = torch.Generator().manual_seed(int(np.random.SeedSequence([int(seed), int(step), int(block)])
                                              .generate_state(1)[0]))
        e, t = torch.randn((NOISE_BLOCK, *elem_shape), generator=g), flow.sample_tau(NOISE_BLOCK, g)
        at = np.nonzero(ids // NOISE_BLOCK == block)[0]
        rows = torch.as_tensor(ids[at] % NOISE_BLOCK)
        eps[at], tau[at] = e[rows], t[rows]
    return eps, tau


# ----------------------------------------------------------------------------- distributed
@dataclass
class Dist:
    """This process's place under ``torchrun`` (rank 0 of 1 without it)."""

    rank: int = 0
    world: int = 1

    @property
    def main(self) -> bool:
        return self.rank == 0

    def shard(self, B: int) -> range:
        """The global sample ids of a batch of B that this rank computes (B must divide evenly)."""
        if B % self.world:
            raise BadInput(f"the batch ({B}) must be a multiple of the number of processes ({self.world})")
        k = B // self.world
        return range(self.rank * k, (self.rank + 1) * k)


def init_dist(device: torch.device) -> Dist:
    """Join the process group when launched by torchrun (gloo on CPU, NCCL on GPUs)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Dist()
    import torch.distributed as dist

    if not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    return Dist(dist.get_rank(), dist.get_world_size())


class LossModule(torch.nn.Module):
    """``forward(batch) = loss_fn(model, batch)``, so DistributedDataParallel can hook the model's gradients."""

    def __init__(self, model: torch.nn.Module, loss_fn):
        super().__init__()
        self.model, self.loss_fn = model, loss_fn

    def forward(self, batch):
        return self.loss_fn(self.model, batch)


# ----------------------------------------------------------------------------- the loop
@dataclass
class State:
    """What a resumable checkpoint holds besides the weights."""

    step: int = 0                         # optimiser steps done
    history: dict = None                  # step, loss, lr, val_step, val_loss lists
    best: dict = None                     # state dict of the lowest validation loss so far
    best_step: int = -1                   # its step
    best_val: float = float("inf")        # its validation loss
    seconds: float = 0.0                  # training wall time so far

    def __post_init__(self):
        self.history = self.history or {"step": [], "loss": [], "lr": [], "val_step": [], "val_loss": []}


def trainable(model: torch.nn.Module) -> list:
    return [p for p in model.parameters() if p.requires_grad]


def fit(model, make_batch, loss_fn, val_loss, st: LoopSettings, seed: int, save, state: State | None = None,
        optimizer_state: dict | None = None, dist: Dist | None = None, progress: bool = True, desc: str = "train",
        keep: str = "best"):
    """Train ``model`` for ``st.steps`` steps.

    make_batch(step, ids) -> the batch of global sample ids ``ids`` of step ``step``;
    loss_fn(model, batch) -> scalar (mean over the batch's samples, each weighing 1/len);
    val_loss(model) -> float on fixed validation samples; save(model, opt, state) writes
    a resumable checkpoint (called every ``CKPT_EVERY`` steps once ``CKPT_SECONDS`` have passed since the last,
    and at the end, rank 0 only);
    ``keep``: the weights saved as ``best``, "best" (lowest validation loss) or "final" (:data:`KEEPS`).
    Returns the final State.
    """
    from tqdm import tqdm

    if keep not in KEEPS:
        raise BadInput(f"keep must be one of {', '.join(KEEPS)}, got {keep!r}")
    dist, state = dist or Dist(), state or State()
    params = trainable(model)
    opt = torch.optim.AdamW(params, lr=st.lr, betas=(0.9, 0.95), weight_decay=st.weight_decay, foreach=True)
    if optimizer_state is not None:
        opt.load_state_dict(optimizer_state)
    net = LossModule(model, loss_fn)
    if dist.world > 1:
        # static_graph: every step uses the same weights (a frozen segmentation head never gets a gradient),
        # found in the first step instead of searched at every one; the buffers (rotary tables) never change.
        # torch 2.13 warns that broadcast_buffers is deprecated, in every process: the setting is still the
        # one that never syncs them, so the warning is silenced rather than shown to every --procs run
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=".*broadcast_buffers.*", category=FutureWarning)
            net = torch.nn.parallel.DistributedDataParallel(net, static_graph=True, broadcast_buffers=False)
    ids = dist.shard(st.batch)
    device = next(model.parameters()).device
    bar = tqdm(range(state.step, st.steps), desc=desc, disable=not (progress and dist.main),
               initial=state.step, total=st.steps)
    t0 = time.perf_counter() - state.seconds
    saved = time.perf_counter()
    for step in bar:
        for g in opt.param_groups:
            g["lr"] = lr_at(step, st.lr, st.warmup, st.steps, st.decay)
        model.train()
        with autocast(st.precision, device):
            loss = net(make_batch(step, ids))   # mean over this rank's B / N samples; DDP averages the N ranks
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, st.clip)
        opt.step()
        h = state.history
        h["step"].append(step), h["loss"].append(_global_mean(loss.detach(), dist)), h["lr"].append(opt.param_groups[0]["lr"])
        state.step = step + 1
        if state.step % st.val_every == 0 or state.step == st.steps:
            _validate(model, val_loss, state, keep == "final")
            bar.set_postfix(loss=f"{np.mean(h['loss'][-20:]):.3f}", val=f"{h['val_loss'][-1]:.3f}")
        due = state.step % CKPT_EVERY == 0 and time.perf_counter() - saved >= CKPT_SECONDS
        if dist.main and (due or state.step == st.steps):
            state.seconds = time.perf_counter() - t0
            save(model, opt, state)
            saved = time.perf_counter()
    state.seconds = time.perf_counter() - t0
    return state


def _global_mean(loss: torch.Tensor, dist: Dist) -> float:
    """The loss of the whole global batch (the mean of the ranks' equal shards)."""
    if dist.world > 1:
        import torch.distributed as tdist

        loss = loss.clone()
        tdist.all_reduce(loss)
        loss = loss / dist.world
    return float(loss)


def _validate(model, val_loss, state: State, take: bool = False) -> None:
    """The validation loss into the history; the weights become ``best`` if it is the lowest (or ``take``)."""
    model.eval()
    with torch.no_grad():
        v = float(val_loss(model))
    state.history["val_step"].append(state.step)
    state.history["val_loss"].append(v)
    if v < state.best_val or take:
        state.best_val, state.best_step = v, state.step
        state.best = {k: t.detach().cpu().clone() for k, t in model.state_dict().items()}


def state_to_dict(state: State) -> dict:
    return {"step": state.step, "history": copy.deepcopy(state.history), "best": state.best,
            "best_step": state.best_step, "best_val": state.best_val, "seconds": state.seconds}


def state_from_dict(d: dict) -> State:
    return State(int(d["step"]), d["history"], d["best"], int(d["best_step"]), float(d["best_val"]),
                 float(d.get("seconds", 0.0)))


def save_loss_curve(history: dict, path, title: str) -> Path:
    """Training loss (running mean) and validation loss against the step, as a PNG."""
    from matplotlib.figure import Figure  # no pyplot: a notebook's backend stays as it is

    loss = np.asarray(history["loss"], float)
    k = max(1, min(50, len(loss) // 10))
    smooth = np.convolve(loss, np.ones(k) / k, mode="valid") if len(loss) else loss
    fig = Figure(figsize=(6, 3.5), dpi=100)
    ax = fig.subplots()
    ax.plot(history["step"], loss, color="0.8", lw=0.8, label="training loss")
    ax.plot(np.asarray(history["step"][k - 1:]), smooth, color="C0", lw=1.5, label=f"training (mean of {k})")
    if history["val_step"]:
        ax.plot(history["val_step"], history["val_loss"], "o-", color="C3", ms=3, label="validation")
    ax.set(xlabel="step", ylabel="flow-matching loss", title=title, yscale="log")
    ax.legend(fontsize=8)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    return Path(path)

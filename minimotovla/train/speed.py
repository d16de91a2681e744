"""Speed of what the experiment spends its time on: the Predictor trained on a cached prefix, and the cache.

At the ``frozen`` preset a policy is (1) the frozen VLM's KV cache h of every training frame, built once
(``train/prefix_cache.py``: one ``encode_prefix`` per frame and augmentation copy), then (2) 24000 steps of the
Predictor alone on h: per step the batch's h is gathered from the cache, noise eps and time tau are drawn,
and the flow-matching loss L_action, its backward, clipping and AdamW run (``train/stage2.py``). Stage 1 with
``cache_copies`` runs the same path on point-cloud chunks (``train/stage1.py``). Both are timed here on a
*synthetic* cache of the real shapes (the classroom model, 64 image tokens + the padded prompt), with the
very functions the stages call (:class:`PrefixCache` ``.get``, ``loop.sample_noise``, ``stage2.action_loss``,
``stage1.masked_points_loss``), so the figure moves when the training path gets faster or slower, and nothing
needs a dataset. FLOPs are counted by ``torch.utils.flop_counter`` (every matmul, the attention over the cache included:
``attention.cached_attention`` computes it with matmuls) and compared with the machine's measured float32
matmul rate (``bench.matmul_flops``), whatever precision the step runs in; a bfloat16 matmul runs about 2.5x
that rate on CPUs with AVX-512 BF16, so a bf16 step can pass 100 %. Stage 2 is timed at the ``frozen`` preset's
batch and precision and at the earlier recipe's (batch 64, float32), in this process and with two processes
of one thread each (``train --procs 2``, ``parallel.py``), whose rate is set against twice the one-thread peak.

``python -m minimotovla bench`` prints these figures beside the model's.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import torch

from ..model import MotoVLA, io_shapes, model_config
from ..utils import median_ms
from . import grounding
from .loop import sample_noise, storage_dtype, trainable
from .prefix_cache import PrefixCache


def _median_s(fn, repeats: int) -> float:
    return median_ms(fn, repeats, warmup=2)["median_ms"] / 1e3


def prompt_width(tok) -> int:
    """Tokens of the longest task prompt, padded as the cache pads them (``tokens_for``)."""
    from ..sim.tasks import TASKS
    from .runs import tokens_for

    return tokens_for(tok, [t.instruction for t in TASKS.values()])[0].shape[1]


def synthetic_cache(model: MotoVLA, n: int, width: int, copies: int = 1, seed: int = 0) -> PrefixCache:
    """A :class:`PrefixCache` of ``n`` samples with random keys and values of the real shapes: per layer
    (copies, n, 2, Hkv, L, hd), L = image tokens + ``width`` prompt tokens, the prompt's last 3 padding."""
    v = model.cfg.vlm
    L = v.vision.n_patches + width
    g = torch.Generator().manual_seed(seed)
    kv = [torch.randn(copies, n, 2, v.n_kv_heads, L, v.head_dim, generator=g) for _ in range(v.depth)]
    valid = torch.ones(n, L, dtype=torch.bool)
    valid[:, L - 3:] = False
    return PrefixCache.from_tensors(kv, valid)


def stage2_model(preset: str = "classroom", vocab: int = 300, boxes: bool = True) -> MotoVLA:
    """The stage-2 network of ``preset`` (action IO; with boxes 4 more state numbers), VLM frozen."""
    cfg = model_config(preset, vocab)
    extra = grounding.N_BOX if boxes else 0
    cfg.predictor = replace(cfg.predictor, proprio_dim=cfg.predictor.proprio_dim + extra)
    model = MotoVLA(cfg, ("actions",)).train()
    model.vlm.requires_grad_(False)
    return model


def cached_step(model: MotoVLA, cache: PrefixCache, io: str = "actions", seed: int = 0, precision: str = "fp32",
                ddp: bool = False):
    """``step(B, s)``: one optimiser step of stage ``io`` on the cached prefix (the stages' own pieces), in
    ``precision`` (``loop.autocast``); ``ddp``: through DistributedDataParallel (a process group must exist)."""
    from .loop import LossModule, autocast
    from .stage1 import masked_points_loss
    from .stage2 import action_loss

    params = trainable(model)
    opt = torch.optim.AdamW(params, lr=1e-4, betas=(0.9, 0.95))
    net = LossModule(model, lambda m, b: action_loss(m, b) if io == "actions" else masked_points_loss(m, b, io))
    if ddp:
        net = torch.nn.parallel.DistributedDataParallel(net)
    s_shape, e_shape = io_shapes(io, model.cfg.predictor)
    c = model.cfg.predictor.chunk

    def batch(B: int, s: int) -> dict:
        rng = np.random.default_rng([seed, s])
        j, k = rng.integers(cache.n, size=B), rng.integers(cache.copies, size=B)
        eps, tau = sample_noise(range(B), (c, *e_shape), seed, s)
        b = {"h": cache.get(j, k), "state": torch.randn(B, *s_shape), "x": torch.randn(B, c, *e_shape),
             "eps": eps, "tau": tau}
        if io != "actions":
            b["mask"] = torch.ones(B, c, e_shape[0], dtype=torch.bool)
        return b

    def step(B: int, s: int = 0):
        b = batch(B, s)
        with autocast(precision, "cpu"):
            loss = net(b)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        return loss
    return step


def cached_training_speed(model: MotoVLA, cache: PrefixCache, batch: int, repeats: int, peak: float,
                          io: str = "actions", precision: str = "fp32", procs: int = 1) -> dict:
    """Samples/s of the Predictor trained on ``cache`` at (global) ``batch`` in ``precision``, and its share of
    the matmul rate ``peak`` (float32, at the threads or processes timed). ``procs`` > 1: under a process
    group of that many processes, each computing batch / procs samples per step (``train --procs``)."""
    from torch.utils.flop_counter import FlopCounterMode

    step = cached_step(model, cache, io, precision=precision, ddp=procs > 1)
    B = batch // procs
    with FlopCounterMode(display=False) as fc:
        step(B)
    flops = fc.get_total_flops() * procs
    counter = iter(range(1, 10**9))
    dt = _median_s(lambda: step(B, next(counter)), repeats)
    return {"batch": batch, "precision": precision, "procs": procs, "samples_per_s": batch / dt, "step_ms": dt * 1e3,
            "mflop_per_sample": flops / batch / 1e6, "fraction_of_matmul_peak": flops / dt / peak}


def _procs_worker(rank: int, procs: int, port: int, job: dict, out) -> None:
    """One process of :func:`procs_training_speed`: the same synthetic model and cache, one thread."""
    import os

    import torch.distributed as tdist

    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    torch.set_num_threads(1)
    tdist.init_process_group("gloo", rank=rank, world_size=procs)
    try:
        torch.manual_seed(0)
        actor = stage2_model(job["preset"], job["vocab"], boxes=True)
        cache = synthetic_cache(actor, job["n"], job["width"], copies=2)
        cache.kv = [t.to(storage_dtype(job["precision"])) for t in cache.kv]
        r = cached_training_speed(actor, cache, job["batch"], job["repeats"], job["peak"], "actions",
                                  job["precision"], procs)
        if rank == 0:
            out["result"] = r
    finally:
        tdist.destroy_process_group()


def procs_training_speed(tok, peak_one: float, preset: str, batch: int, precision: str, repeats: int, n: int,
                         procs: int = 2) -> dict:
    """:func:`cached_training_speed` of stage 2 with ``procs`` processes of one thread (``train --procs``),
    against ``procs`` x the one-thread matmul rate ``peak_one``; the process start is not timed."""
    import torch.multiprocessing as mp

    from .parallel import free_port

    job = {"preset": preset, "vocab": len(tok), "n": n, "width": prompt_width(tok), "batch": batch,
           "precision": precision, "repeats": repeats, "peak": peak_one * procs}
    with mp.Manager() as manager:
        out = manager.dict()
        mp.spawn(_procs_worker, args=(procs, free_port(), job, out), nprocs=procs, join=True)
        return dict(out["result"])


def cache_build_speed(model: MotoVLA, tok, batch: int, repeats: int, precision: str = "fp32") -> dict:
    """Samples/s of building the cache: the frozen VLM's ``encode_prefix`` of a batch of frames, no gradients,
    in ``precision`` (a bf16 cache is computed under autocast, ``prefix_cache.py``)."""
    from .loop import autocast
    from .runs import tokens_for

    image = torch.rand(batch, 3, model.cfg.vlm.vision.image_size, model.cfg.vlm.vision.image_size)
    tokens, valid = tokens_for(tok, ["put the red cube on the plate"] * batch)
    model.eval()
    with torch.no_grad(), autocast(precision, "cpu"):
        dt = _median_s(lambda: model.encode_prefix(image, tokens, valid), repeats)
    model.train()
    return {"batch": batch, "precision": precision, "samples_per_s": batch / dt, "batch_ms": dt * 1e3}


EARLIER_RECIPE = {"batch": 64, "precision": "fp32"}  # the frozen preset's stage 2 before: 24000 x 64 in float32


def experiment_speed(tok, peak: float, preset: str = "classroom", repeats: int = 10, n: int = 2048,
                     procs: int = 2, peak_one: float | None = None) -> dict:
    """The figures ``bench`` prints for the experiment's path, at ``preset``'s network sizes: stage 2 at the
    ``frozen`` preset's batch and precision (``train/stage2.py: STAGE2``) and at the earlier recipe's
    (:data:`EARLIER_RECIPE`), in this process; the frozen recipe with ``procs`` processes (``train --procs``;
    ``peak_one``: the one-thread matmul rate, default ``peak``); stage 1 at the classroom preset's batch and
    precision; building the cache."""
    from .stage1 import STAGE1
    from .stage2 import STAGE2

    frozen, s1 = STAGE2["frozen"].loop, STAGE1["classroom"].loop
    width = prompt_width(tok)
    actor = stage2_model(preset, len(tok), boxes=True)
    cache = synthetic_cache(actor, n, width, copies=2)
    low = PrefixCache.from_tensors([t.to(storage_dtype(frozen.precision)) for t in cache.kv], cache.valid)
    out = {"prompt_tokens": width, "prefix_tokens": cache.kv[0].shape[-2],
           "stage2_cached": cached_training_speed(actor, low, frozen.batch, repeats, peak, precision=frozen.precision),
           "stage2_cached_earlier": cached_training_speed(actor, cache, EARLIER_RECIPE["batch"], repeats, peak,
                                                          precision=EARLIER_RECIPE["precision"]),
           "cache_build": cache_build_speed(actor, tok, 256, max(3, repeats // 2), frozen.precision)}
    if procs > 1:
        out["stage2_cached_procs"] = procs_training_speed(tok, peak_one or peak, preset, frozen.batch,
                                                          frozen.precision, repeats, n, procs)
    points = MotoVLA(model_config(preset, len(tok)), ("points",)).train()
    points.vlm.requires_grad_(False)
    s1_cache = low if s1.precision == frozen.precision else cache
    out["stage1_cached"] = cached_training_speed(points, s1_cache, s1.batch, max(3, repeats // 2), peak, "points",
                                                 s1.precision)
    return out

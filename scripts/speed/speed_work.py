"""A fixed amount of stage-2 training work, to time as a whole process (``results/speed/README.md``).

    python scripts/speed/speed_work.py SAMPLES BATCH PRECISION PROCS [THREADS]

runs SAMPLES / BATCH optimiser steps of the frozen preset's Predictor on a synthetic prefix cache of the classroom
sizes (``train/speed.py``): with PROCS 1 in this process on THREADS threads (default 1), with PROCS > 1 as
``bench``'s data-parallel figure (``speed.procs_training_speed``: PROCS processes of one thread, SAMPLES / BATCH
steps in all). PRECISION is fp32 or bf16. A revision from before ``--precision`` takes ``fp32 1`` only.
Timed with ``/usr/bin/time`` (or any whole-process timer), two such commands compare two revisions or recipes.
"""
import sys

import torch


def main():
    samples, B, precision, procs = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3], int(sys.argv[4])
    from minimotovla.train import speed
    from minimotovla.train.stage0_data import build_tokenizer

    tok = build_tokenizer()
    steps = samples // B
    if procs == 1:
        torch.set_num_threads(int(sys.argv[5]) if len(sys.argv) > 5 else 1)
        actor = speed.stage2_model("classroom", len(tok))
        cache = speed.synthetic_cache(actor, 2048, speed.prompt_width(tok), 2)
        if precision == "fp32":
            step = speed.cached_step(actor, cache)
        else:
            cache.kv = [t.to(torch.bfloat16) for t in cache.kv]
            step = speed.cached_step(actor, cache, precision=precision)
        for s in range(steps):
            step(B, s)
    else:  # steps - 3 timed + 3 (the FLOP count, two warm-up steps) per process
        speed.procs_training_speed(tok, 1e9, "classroom", B, precision, repeats=max(1, steps - 3), n=2048, procs=procs)


if __name__ == "__main__":
    main()

"""The top operators of one stage-2 training step on the cached prefix (``results/speed/README.md``).

    python scripts/speed/profile_step.py BATCH PRECISION

profiles steps of the frozen preset's Predictor on a synthetic prefix cache of the classroom sizes
(``train/speed.py``), one thread, after five warm-up steps, and prints ``torch.profiler``'s table by self CPU
time. PRECISION is fp32 or bf16 (a revision from before ``--precision``: fp32 only).
"""
import sys

import torch


def main():
    torch.set_num_threads(1)
    B, precision = int(sys.argv[1]), sys.argv[2]
    from torch.profiler import ProfilerActivity, profile

    from minimotovla.train import speed
    from minimotovla.train.stage0_data import build_tokenizer

    tok = build_tokenizer()
    actor = speed.stage2_model("classroom", len(tok))
    cache = speed.synthetic_cache(actor, 2048, speed.prompt_width(tok), 2)
    if precision == "fp32":
        step = speed.cached_step(actor, cache)
    else:
        cache.kv = [t.to(torch.bfloat16) for t in cache.kv]
        step = speed.cached_step(actor, cache, precision=precision)
    for s in range(5):
        step(B, s)
    n = max(10, 2560 // B)
    with profile(activities=[ProfilerActivity.CPU]) as p:
        for s in range(n):
            step(B, s + 10)
    print(f"stage-2 cached step, batch {B}, {precision}, 1 thread, {n} steps profiled")
    print(p.key_averages().table(sort_by="self_cpu_time_total", row_limit=14))


if __name__ == "__main__":
    main()

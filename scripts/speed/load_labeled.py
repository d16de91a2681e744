"""What one process of ``train --stage 2 --preset frozen --procs 2`` does before its prefix cache encodes anything
(``results/speed/side_by_side/README.md``): load the labeled set, label the frames' box centres from the
simulator, and read its share (every other batch of training frames) of the frames at the VLM's size.

    python scripts/speed/load_labeled.py

A revision from before ``load_labeled(preload_frames=...)`` preloads every frame instead; time two revisions as
whole processes (``/usr/bin/time``), each with ``PYTHONPATH`` its checkout.
"""
import inspect

import torch


def main():
    torch.set_num_threads(1)
    from minimotovla.train import stage2 as s2

    st = s2.stage2_settings("frozen")
    lazy = "preload_frames" in inspect.signature(s2.load_labeled).parameters
    ds = s2.load_labeled("frozen", 96, 0.1, None, False, **({"preload_frames": False} if lazy else {}))
    s2.add_boxes(ds, st, "frozen")
    rows = ds.split_index("train")
    for e in sorted({int(e) for s in range(0, len(rows), 512) for e in rows[s:s + 256, 0]}):   # rank 0's batches
        ds.frames.get(ds.paths[e], ds.seeds[e])
    print(f"{len(ds.paths)} episodes, {len(rows)} training frames")


if __name__ == "__main__":
    main()

"""Training on every core: N processes of one thread each, data-parallel (``train --procs N``).

At the classroom sizes the Predictor's matrices are small (a few hundred rows per step), so a second
thread inside one process buys little: most operations are too short to split. Two *processes*, each
computing half of every batch on its own core, with their gradients averaged after each backward pass
(DistributedDataParallel over ``gloo``, ``loop.fit``), run faster: at the frozen preset's stage 2, 4809 against
3600 samples/s on one thread (``bench``, ``results/speed/README.md``; the gradient exchange and the shared
memory bandwidth take the rest). ``loop.py`` makes such a run the same function of (seed, step, sample) as a
one-process run of the same global batch.

:func:`launch` starts the N processes (``torch.multiprocessing.spawn``; their process group listens on
127.0.0.1 only). :func:`shared_empty` gives all of them one tensor in shared memory, so that the frozen
VLM's KV cache (``prefix_cache.py``) is built once, each process encoding its share of the frames, and
held once in memory instead of N times; :func:`main_first` lets rank 0 alone generate or lift what is
missing from the home before the others read it.
"""
from __future__ import annotations

import os
import socket
import uuid
from contextlib import contextmanager
from pathlib import Path

import torch

SHM = Path("/dev/shm")  # shared memory on Linux; elsewhere the system's temporary folder


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _die_with_parent() -> None:
    """On Linux, have this process end when the process that started it ends (a killed ``train --procs`` leaves
    no process training on without it)."""
    import ctypes
    import signal
    import sys

    if sys.platform.startswith("linux"):
        try:
            ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, int(signal.SIGTERM))   # PR_SET_PDEATHSIG
        except (OSError, AttributeError):
            pass


INTERRUPTED = 130  # the exit status of a process Ctrl-C stopped (interrupts.py)


def _child(rank: int, fn, args, procs: int, port: int, out) -> None:
    from ..__main__ import BAD_INPUT

    _die_with_parent()

    os.environ.update(RANK=str(rank), LOCAL_RANK=str(rank), WORLD_SIZE=str(procs), MASTER_ADDR="127.0.0.1",
                      MASTER_PORT=str(port))
    torch.set_num_threads(1)
    try:
        out[rank] = fn(args)
    except BAD_INPUT as exc:                                     # the parent reports it as one error line
        out[f"error {rank}"] = str(exc)
        raise SystemExit(2) from None
    except KeyboardInterrupt:                                    # Ctrl-C: the parent says so, once
        raise SystemExit(INTERRUPTED) from None


def launch(fn, args, procs: int) -> int:
    """Run ``fn(args)`` in ``procs`` processes of one thread each, joined in one process group (``loop.init_dist``
    reads ``WORLD_SIZE`` and ``RANK``); returns rank 0's exit code. An error in any process stops them all; a
    bad-input error there is raised here as a ``BadInput``."""
    import logging

    import torch.multiprocessing as mp

    from ..interrupts import Interrupted
    from ..utils import BadInput

    logging.getLogger("torch.multiprocessing.spawn").setLevel(logging.ERROR)   # no "terminating process" notes
    with mp.Manager() as manager:
        out = manager.dict()
        try:
            mp.spawn(_child, args=(fn, args, procs, free_port(), out), nprocs=procs, join=True)
        except (mp.ProcessRaisedException, mp.ProcessExitedException) as exc:
            errors = [v for k, v in sorted(out.items(), key=str) if str(k).startswith("error")]
            if errors:
                raise BadInput(errors[0]) from None
            if getattr(exc, "exit_code", None) == INTERRUPTED:
                raise Interrupted("training stopped at its last checkpoint", "add --resume to continue") from None
            raise
        return int(out.get(0, 1))


def _job(job) -> int:
    fn, kwargs = job
    fn(**kwargs)
    return 0


def call(fn, procs: int, **kwargs) -> None:
    """``fn(**kwargs)`` in ``procs`` processes (:func:`launch`), for a function whose result is written to disk
    (``train_stage1``, ``train_stage2``: a checkpoint); in this process when ``procs`` is 1."""
    if procs <= 1:
        fn(**kwargs)
    else:
        launch(_job, (fn, kwargs), procs)


def shared_empty(shape, dtype: torch.dtype, dist) -> torch.Tensor:
    """An uninitialised tensor that every process of ``dist`` (``loop.Dist``) sees, in shared memory: rank 0
    names a file, each process maps it, and the name is removed once all have (the memory stays until the
    last process ends). One process alone gets ``torch.empty``."""
    if dist.world <= 1:
        return torch.empty(shape, dtype=dtype)
    import tempfile

    import torch.distributed as tdist

    folder = SHM if SHM.is_dir() else Path(tempfile.gettempdir())
    name = [str(folder / f"minimotovla-{uuid.uuid4().hex}") if dist.main else None]
    tdist.broadcast_object_list(name, src=0)
    numel = 1
    for d in shape:
        numel *= int(d)
    try:
        t = torch.from_file(name[0], shared=True, size=numel, dtype=dtype).view(shape)
        tdist.barrier()                                         # every process has mapped it
    finally:
        if dist.main:
            Path(name[0]).unlink(missing_ok=True)
    return t


@contextmanager
def main_first(dist):
    """Run the block in rank 0 first, then in the other processes: what it generates or lifts into the
    home (datasets, lifted clouds) is written by one process, and the others find it done."""
    if not dist.main:
        barrier(dist)
    yield
    if dist.main:
        barrier(dist)


def barrier(dist) -> None:
    """Wait until every process of ``dist`` gets here (nothing to wait for alone)."""
    if dist.world > 1:
        import torch.distributed as tdist

        tdist.barrier()

"""Ctrl-C and worker processes, the same way in every command.

In a terminal, Ctrl-C sends SIGINT to the whole process group: the command's main process and every
worker it started. The rules:

- **Workers ignore Ctrl-C; the main process decides.** A worker is started with SIGINT ignored
  (:func:`ctrl_c_ignored` around its start: a Python started with SIGINT ignored keeps ignoring it, so
  not even its imports are interrupted) and calls :func:`worker_setup` first. Then SIGTERM raises
  SystemExit in it, so the ``finally`` of ``utils.atomic_path`` removes a half-written file, and it ends
  when its parent ends (:func:`die_with_parent`): a killed command leaves no worker running.
- **The main process finishes the unit of work it is in.** Inside :func:`deferred_ctrl_c` the first
  Ctrl-C only sets a flag, which the loop reads between two units of work (an episode, a training
  step); a second Ctrl-C raises KeyboardInterrupt at once. Waiting on threads and queues this way
  never has KeyboardInterrupt raised inside a lock.
- **It stops its workers and keeps what is finished.** :func:`stop_processes` (SIGTERM, a short wait,
  then SIGKILL) and :func:`remove_temporaries` (what a killed worker may leave of ``atomic_path``), then
  :class:`Interrupted`, whose message says what was kept. ``__main__`` prints it as one line on stderr
  and exits with status 130 (128 + SIGINT, the shell's convention); the same command run again continues.
"""
from __future__ import annotations

import contextlib
import os
import re
import signal
import sys
import threading
import time
from pathlib import Path

EXIT_STATUS = 130  # the exit status of an interrupted command (128 + SIGINT)
AGAIN = "run the same command again to continue"
GRACE_SECONDS = 3.0  # how long a worker told to stop (SIGTERM) may take before it is killed
# the temporary files of utils.atomic_path: ".<stem>.<8 random characters>.tmp<suffix>"
TEMPORARY = re.compile(r"^\..+\.[A-Za-z0-9_]{8}\.tmp(\.[^.]+)?$")


class Interrupted(KeyboardInterrupt):
    """Ctrl-C, with what was kept: ``__main__`` prints ``interrupted: <kept>; <hint>`` and exits 130."""

    def __init__(self, kept: str, hint: str = AGAIN):
        super().__init__(kept, hint)
        self.kept, self.hint = kept, hint

    @classmethod
    def counted(cls, done: int, total: int, what: str = "episodes", verb: str = "kept",
                hint: str = AGAIN) -> Interrupted:
        """``interrupted: 5 of 20 episodes kept; ...``."""
        return cls(f"{done} of {total} {what} {verb}", hint)

    def __str__(self) -> str:
        return f"interrupted: {self.kept}; {self.hint}"


def interrupted_line(exc: BaseException) -> str:
    """The line a command prints when ``exc`` (a KeyboardInterrupt) ended it."""
    return str(exc) if isinstance(exc, Interrupted) else "interrupted"


# ------------------------------------------------------------------ the main process
class CtrlC:
    """The flag of :func:`deferred_ctrl_c`: ``requested`` once Ctrl-C was pressed."""

    def __init__(self):
        self.requested = False

    def __call__(self, signum, frame) -> None:
        if self.requested:                      # the second Ctrl-C: at once
            raise KeyboardInterrupt
        self.requested = True                   # nothing else here: a signal handler must not take a lock


@contextlib.contextmanager
def deferred_ctrl_c():
    """Inside the block, Ctrl-C sets the yielded :class:`CtrlC`'s ``requested`` instead of raising
    KeyboardInterrupt (the second one raises). Outside the main thread, or where SIGINT is ignored or
    already deferred, nothing changes (the flag of an enclosing block is yielded)."""
    if threading.current_thread() is not threading.main_thread():
        yield CtrlC()
        return
    before = signal.getsignal(signal.SIGINT)
    if isinstance(before, CtrlC):
        yield before
        return
    flag = CtrlC()
    if before is signal.default_int_handler:
        signal.signal(signal.SIGINT, flag)
    try:
        yield flag
    finally:
        if before is signal.default_int_handler:
            signal.signal(signal.SIGINT, before)


@contextlib.contextmanager
def ctrl_c_ignored():
    """SIGINT ignored inside the block (main thread only): a worker process started here inherits that."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    before = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, before)


def stop_processes(procs, grace: float = GRACE_SECONDS) -> None:
    """End ``procs`` (``multiprocessing`` processes): SIGTERM, up to ``grace`` seconds, then SIGKILL."""
    procs = [p for p in procs if p.is_alive()]
    for p in procs:
        p.terminate()
    deadline = time.monotonic() + grace
    for p in procs:
        p.join(max(0.0, deadline - time.monotonic()))
    for p in procs:
        if p.is_alive():
            p.kill()
            p.join()


def remove_temporaries(folder) -> list[Path]:
    """Remove the temporary files of ``utils.atomic_path`` that a killed process left in ``folder``
    (not below it); the paths removed. Call it once the processes that wrote there have ended."""
    folder, gone = Path(folder), []
    if not folder.is_dir():
        return gone
    for path in folder.iterdir():
        if TEMPORARY.match(path.name) and path.is_file():
            path.unlink(missing_ok=True)
            gone.append(path)
    return gone


def spawn_executor(workers: int):
    """A ``ProcessPoolExecutor`` of ``workers`` spawned processes that run :func:`worker_setup` first.
    Submit its jobs inside :func:`ctrl_c_ignored` (its workers start at the first submissions)."""
    from concurrent.futures import ProcessPoolExecutor
    from multiprocessing import get_context

    return ProcessPoolExecutor(workers, mp_context=get_context("spawn"), initializer=worker_setup)


def finished(fn, jobs: list, pool, ctrl_c: CtrlC):
    """``fn(job)`` of every job as each finishes, in this process (``pool`` None) or in ``pool``'s workers
    (:func:`spawn_executor`), until all are done or ``ctrl_c`` is requested (read between two jobs). A pool's
    workers are then stopped at once (:func:`stop_executor`): the jobs they were running are lost."""
    from concurrent.futures import FIRST_COMPLETED, wait

    if pool is None:
        for job in jobs:
            if ctrl_c.requested:
                return
            yield fn(job)
        return
    with ctrl_c_ignored():                       # the workers start here, and inherit SIGINT ignored
        pending = {pool.submit(_in_worker, fn, job) for job in jobs}
    try:
        while pending and not ctrl_c.requested:
            done, pending = wait(pending, timeout=0.2, return_when=FIRST_COMPLETED)
            for future in done:
                yield future.result()
    finally:
        if pending:
            stop_executor(pool)


def _in_worker(fn, job):
    """``fn(job)`` in a pool's worker; told to stop (SIGTERM: SystemExit, once ``finally`` blocks ran), the
    worker ends instead of starting the next job it holds."""
    try:
        return fn(job)
    except SystemExit as exc:
        os._exit(exc.code if isinstance(exc.code, int) else 1)


def stop_executor(pool) -> None:
    """Cancel the jobs a ``ProcessPoolExecutor`` has not started, end its workers now and shut it down."""
    if hasattr(pool, "terminate_workers"):                  # Python 3.14
        pool.terminate_workers()
    else:                                                   # before: the executor's own table of its workers
        procs = list((getattr(pool, "_processes", None) or {}).values())    # (shutdown forgets it)
        pool.shutdown(wait=False, cancel_futures=True)
        stop_processes(procs)
    pool.shutdown(wait=True)


# ------------------------------------------------------------------ a worker process
def _exit_on_sigterm(signum, frame):
    if not threading.main_thread().is_alive():     # the interpreter is ending (atexit): nothing left to clean up
        os._exit(128 + signum)
    raise SystemExit(128 + signum)


def worker_setup() -> None:
    """The first call of a worker process: Ctrl-C ignored (the main process decides), SIGTERM raises
    SystemExit (``finally`` blocks run: no half-written file), and the worker ends with its parent."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, _exit_on_sigterm)
    die_with_parent()


def die_with_parent(sig: int = signal.SIGTERM) -> None:
    """On Linux, have this process receive ``sig`` when the process that started it ends
    (``PR_SET_PDEATHSIG``); a process whose parent already ended exits now."""
    if not sys.platform.startswith("linux"):
        return
    import ctypes
    import multiprocessing

    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, int(sig))   # 1: PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        return
    parent = multiprocessing.parent_process()
    if parent is not None and os.getppid() != parent.pid:          # it ended before prctl took effect
        os._exit(1)

"""Run a long, pure-Python job in a child process so that it does not hold the server's
interpreter: while one thread parses for seconds, the scheduler thread that steps and
draws every session of the process waits for the GIL (reading an hour-long run.mcap took
8.6 s of CPU). The child is forked from multiprocessing's forkserver (the server's own
threads are not forked), runs at a lower priority than the sessions, does one job and
exits; what the job returns or raises comes back.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import signal
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import TypeVar

T = TypeVar("T")
NICE = 10  # as the evaluation's worker: the real-time sessions keep their core
# What the forkserver imports once, so that a child starts ready: the Tuning tab's
# evaluation worker and the recording reader (importing sim.playback takes 1.5 s).
FORKSERVER_PRELOAD = [
    "console.evaluation",
    "sim.batch",
    "sim.sweep_report",
    "matplotlib.pyplot",
    "sim.playback",
]


class ChildLostError(RuntimeError):
    """The child process died before it answered (killed, or out of memory)."""


def forkserver() -> multiprocessing.context.BaseContext:
    """multiprocessing's forkserver context, preloading FORKSERVER_PRELOAD when it starts.

    The forkserver is a `python -c` started in this process's folder, and Python 3.11's
    forkserver ignores the sys.path multiprocessing hands it: a `sim/` or `console/` in the
    folder the console was started from was preloaded instead of the console's own, and
    every evaluation and recording read failed. PYTHONSAFEPATH keeps that folder out."""
    os.environ.setdefault("PYTHONSAFEPATH", "1")
    context = multiprocessing.get_context("forkserver")
    with contextlib.suppress(ValueError, RuntimeError):
        context.set_forkserver_preload(FORKSERVER_PRELOAD)
    return context


def run_apart(job: Callable[..., T], *args: object) -> T:
    """`job(*args)` in a fresh child process; its result, or its exception re-raised here.
    `job` and its arguments must be picklable (a module-level function)."""
    with ProcessPoolExecutor(1, forkserver(), initializer=_quiet_and_nice) as pool:
        try:
            return pool.submit(job, *args).result()
        except BrokenProcessPool:
            raise ChildLostError(
                "its process stopped before it answered (it may have run out of memory)"
            ) from None


def _quiet_and_nice() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the console's to handle
    os.nice(NICE)

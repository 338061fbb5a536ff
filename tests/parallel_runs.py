"""Scalar runs of a test on every core: long checks (several 200 s runs) in a fraction of
the wall time, each run exactly what `sim.runner.run` gives in this process."""

from __future__ import annotations

import os
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor

from sim.log import Log
from sim.params import SimParams
from sim.runner import run


def run_all(params: Sequence[SimParams]) -> list[Log]:
    """`[run(p) for p in params]`, in worker processes (one per core this process may use)."""
    workers = min(len(params), len(os.sched_getaffinity(0)))
    if workers <= 1:
        return [run(p) for p in params]
    with ProcessPoolExecutor(workers) as pool:
        return list(pool.map(run, params))

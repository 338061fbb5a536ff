"""Closed-loop step cost, real-time factor and memory of the paper scenario.

    python bench/bench_sim.py [--repeats 3] [--instructions]

Prints microseconds per step (best of the repeats, process CPU time, so other load on the
machine inflates it less than wall time), the real-time factor of the 200 s scenario at
dt = 0.01 s, and the peak memory the run allocates (tracemalloc) and the process RSS.
--instructions also counts the instructions of one step under valgrind's callgrind (the
difference between a 11 s and a 1 s run, over 1000 steps, PYTHONHASHSEED=0): a figure that
the machine's load does not move, for comparing two versions of the step.
"""

from __future__ import annotations

import argparse
import os
import re
import resource
import subprocess
import sys
import time
import tracemalloc

import numpy as np

from sim.config import preset
from sim.runner import run
from sim.vehicle import rk4_step


def time_run(repeats: int) -> tuple[float, float, int]:
    params = preset("paper").params
    n_steps = round(params.duration / params.dt)
    best_cpu, best_wall = float("inf"), float("inf")
    for _ in range(repeats):
        wall, cpu = time.perf_counter(), time.process_time()
        run(params)
        best_cpu = min(best_cpu, time.process_time() - cpu)
        best_wall = min(best_wall, time.perf_counter() - wall)
    return best_cpu / n_steps * 1e6, params.duration / best_wall, n_steps


def time_plant(n: int = 20_000) -> float:
    vp = preset("paper").params.vehicle
    x = np.zeros(13)
    x[3] = 1.0
    tau, current = np.ones(6), np.zeros(3)
    cpu = time.process_time()
    for _ in range(n):
        x = rk4_step(vp.plant, x, tau, current, 0.01)
    return (time.process_time() - cpu) / n * 1e6


def peak_memory() -> float:
    tracemalloc.start()
    run(preset("paper").params)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return peak / 2**20


def _instructions(duration: float) -> int:
    code = (
        "from sim.config import preset, with_changes; from sim.runner import run; "
        f"run(with_changes(preset('paper').params, {{'duration': {duration}}}))"
    )
    command = ["valgrind", "--tool=callgrind", "--callgrind-out-file=/dev/null"]
    out = subprocess.run(
        [*command, sys.executable, "-c", code],
        capture_output=True, text=True, check=True, env={**os.environ, "PYTHONHASHSEED": "0"},
    )  # fmt: skip
    return int(re.search(r"Collected : (\d+)", out.stderr).group(1))


def instructions_per_step() -> float:
    return (_instructions(11.0) - _instructions(1.0)) / 1000


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--instructions", action="store_true", help="callgrind count (2 min)")
    args = parser.parse_args()
    us_per_step, rtf, n_steps = time_run(args.repeats)
    plant_us = time_plant()
    peak_mib = peak_memory()
    rss_mib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"paper scenario: 200 s, {n_steps} steps at dt = 0.01 s")
    print(f"  closed-loop step        {us_per_step:8.1f} us  (CPU, best of {args.repeats})")
    print(f"    of which plant RK4    {plant_us:8.1f} us")
    print(f"  real-time factor        {rtf:8.0f} x  (200 s in {200 / rtf:.2f} s wall)")
    print(f"  run memory (peak)       {peak_mib:8.1f} MiB allocated by the run (tracemalloc)")
    print(f"  process max RSS         {rss_mib:8.1f} MiB")
    if args.instructions:
        print(f"  instructions per step   {instructions_per_step() / 1e3:8.0f} k  (callgrind)")


if __name__ == "__main__":
    main()

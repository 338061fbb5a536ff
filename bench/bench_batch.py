"""Throughput of the batch engine (sim.batch) on the paper scenario, against the scalar runner.

    .venv/bin/python bench/bench_batch.py            # 200 s runs: about 2 minutes
    .venv/bin/python bench/bench_batch.py --quick    # 20 s runs, fewer of them
    .venv/bin/python bench/bench_batch.py --cold     # numba's compile and cache load only

Each measurement runs in a fresh (spawned) process, so its peak RSS (ru_maxrss) is its own;
"idle" is such a process after the imports. B = 1, 10 and 100 are timed in CPU seconds of
that process (the machine is shared); B = 1000 is two processes of 500 side by side and is
timed in wall seconds, start to the last result. Runs/s are for runs of --duration seconds
(dt 0.01 s). The engine is the one the sweeps use: `batch_metrics` (the metrics of each run;
`run_batch` also keeps every run's full log, 1.3 MB per 200 s run).

The plant step is a numba kernel (cache=True), as are the scalar loop's control and
guidance: every timed process compiles them or loads them from the cache before its clock
starts; --cold times that start (import, then the first step)
in new interpreters with NUMBA_CACHE_DIR an empty temporary directory (the compile), then the
same directory again (the cache load).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import resource
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace


def _log_mb_per_run(duration: float) -> float:
    """rows x columns x 8 bytes of a full log (log_every 10)."""
    from sim.log import COLUMNS

    return (round(duration / 0.01) // 10 + 1) * len(COLUMNS) * 8 / 1e6


def _params(n: int, first_seed: int, duration: float):
    from sim.config import preset

    paper = preset("paper").params
    return [replace(paper, seed=first_seed + i, duration=duration) for i in range(n)]


def _peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux


def idle() -> float:
    import sim.batch  # noqa: F401

    return _peak_mb()


def _compiled() -> None:
    """The numba kernels compiled or loaded from their cache: one step of one run of the
    batch engine, and one of the scalar loop (its control and guidance kernels too)."""
    from sim.batch import batch_metrics
    from sim.loop import load_kernels

    batch_metrics(_params(1, 0, 0.01))
    load_kernels()


def warm() -> None:
    """Import the engine and hold the worker a moment (so that a second one starts)."""
    _compiled()
    time.sleep(1.0)


_COLD = """
import json, time
clock = lambda: (time.process_time(), time.perf_counter())
marks = [clock()]
import numba
marks.append(clock())
import sim.batch
marks.append(clock())
import bench_batch
bench_batch._compiled()
marks.append(clock())
bench_batch._compiled()
marks.append(clock())
print(json.dumps([[b[i] - a[i] for i in (0, 1)] for a, b in zip(marks, marks[1:])]))
"""


def cold_start() -> None:
    """Import and first step in new interpreters: an empty numba cache, then that cache."""
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache)
        here = os.path.dirname(os.path.abspath(__file__))
        for label in ("empty cache (compile)", "cache load (same dir)"):
            out = subprocess.run([sys.executable, "-c", _COLD], env=env, cwd=here, check=True,
                                 capture_output=True, text=True).stdout  # fmt: skip
            (numba_s, _), (batch_s, _), (first_s, first_w), (again_s, _) = json.loads(out)
            print(f"{label}: import numba {numba_s:.2f} s, sim.batch {batch_s:.2f} s, first"
                  f" step {first_s:.2f} s ({first_w:.2f} s wall; a second one {again_s:.3f} s)"
                  "  (CPU)")  # fmt: skip


def batch_job(n: int, first_seed: int, duration: float) -> tuple[float, float, float, int]:
    """(CPU s, wall s, peak RSS MB, faulted runs) of batch_metrics over n runs."""
    from sim.batch import batch_metrics

    _compiled()
    params = _params(n, first_seed, duration)
    cpu, wall = time.process_time(), time.perf_counter()
    figures = batch_metrics(params)
    cpu, wall = time.process_time() - cpu, time.perf_counter() - wall
    return cpu, wall, _peak_mb(), sum(isinstance(f, str) for f in figures)


def scalar_job(n: int, duration: float) -> tuple[float, float]:
    """(CPU s, peak RSS MB) of sim.runner.run + metrics over n runs, one after the other."""
    from sim.metrics import metrics
    from sim.runner import run

    cpu = time.process_time()
    for p in _params(n, 0, duration):
        metrics(run(p), p)
    return time.process_time() - cpu, _peak_mb()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="20 s runs, B up to 1000 still")
    parser.add_argument("--duration", type=float, help="s per run (default 200, quick 20)")
    parser.add_argument("--cold", action="store_true", help="only the cold start (numba)")
    args = parser.parse_args()
    duration = args.duration or (20.0 if args.quick else 200.0)
    spawn = multiprocessing.get_context("spawn")

    def fresh(fn, *a):
        with ProcessPoolExecutor(1, mp_context=spawn) as pool:
            return pool.submit(fn, *a).result()

    print(f"paper scenario, {duration:g} s runs at dt = 0.01 s ({round(duration / 0.01)} steps)")
    print(f"load average before: {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs")
    cold_start()
    if args.cold:
        return
    print(f"idle worker (imports only): peak RSS {fresh(idle):.0f} MB")
    n_scalar = 1 if args.quick else 2
    cpu, peak = fresh(scalar_job, n_scalar, duration)
    scalar_rate = n_scalar / cpu
    print(f"scalar sim.runner.run: {scalar_rate:7.2f} runs/s (CPU), peak RSS {peak:.0f} MB")
    print(f"{'B':>6} {'runs/s':>9} {'x scalar':>9} {'CPU s':>8} {'peak RSS MB':>12}")
    for b in (1, 10, 100):
        cpu, _, peak, faults = fresh(batch_job, b, 0, duration)
        print(f"{b:6d} {b / cpu:9.2f} {b / cpu / scalar_rate:9.1f} {cpu:8.2f} {peak:12.0f}")
        assert not faults
    with ProcessPoolExecutor(2, mp_context=spawn) as pool:
        for started in [pool.submit(warm) for _ in range(2)]:
            started.result()  # both workers up and imported before the clock starts
        wall = time.perf_counter()
        jobs = [pool.submit(batch_job, 500, seed, duration) for seed in (0, 500)]
        results = [job.result() for job in jobs]
        wall = time.perf_counter() - wall
    cpu = sum(r[0] for r in results)
    peak = max(r[2] for r in results)
    print(f"{1000:6d} {1000 / wall:9.2f} {1000 / wall / scalar_rate:9.1f} {cpu:8.2f} {peak:12.0f}"
          "  (2 processes x 500, wall time; peak RSS per process)")  # fmt: skip
    each = ", ".join(f"{r[0]:.1f} s CPU in {r[1]:.1f} s" for r in results)
    print(f"1000 runs: {wall:.1f} s wall ({each}; load average {os.getloadavg()[0]:.2f})")
    slowest = max(r[0] for r in results)
    print(f"  on two idle cores the wall would be about the larger CPU time, {slowest:.1f} s")
    print(f"run_batch also keeps full logs: {_log_mb_per_run(duration):.2f} MB per run")
    assert not any(r[3] for r in results)


if __name__ == "__main__":
    main()

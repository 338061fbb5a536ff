"""`auv-sim sweep`: Monte Carlo runs and parameter sweeps, on the local cores or a Dask cluster.

A sweep is a base scenario, a list of configurations (the base with the values of a grid
and/or random draws set) and a list of seeds. Run (c, s) is configuration c with scenario
seed s: the seeds are common to all configurations (common random numbers), so every
configuration meets the same divers, currents, model errors and sensor noise.

For the next tool (`auv-sim tune`, the console's "evaluate over N seeds"):

- `evaluate(params_list, workers=None, cluster=None, progress=None)` evaluates any list of
  `SimParams` with the chunked executor and returns, in order, a metrics dict per run (the
  keys of `sim.metrics.metrics`) or the error text of a run that faulted.
- `sim.sweep_report.summary_statistics(results)` reduces one configuration's results to
  median / p5 / p95 / worst of each metric and the fraction of runs within r_safe +- 0.5 m.

Each chunk of runs is one batch of the numpy batch engine (`sim.batch.batch_metrics`),
in local worker processes or Dask workers. The file format, the CLI and the outputs are
described in the README ("Monte Carlo and sweeps") and in `examples/`; running on a
cluster in docs/cluster.md.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import hashlib
import io
import itertools
import json
import math
import os
import re
import signal
import sys
import time
import uuid
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from sim.batch import batch_metrics
from sim.config import PRESETS, ConfigError, field_problems, load, read_table, to_dict, validate
from sim.log import write_atomic
from sim.metrics import METRIC_NAMES
from sim.params import SimParams

Result = dict[str, float] | str  # a run's metrics, or the error text of a run that faulted
Progress = Callable[[float, int], None]  # progress(runs done, with those in flight; in all)

ENGINE = "sim.batch.batch_metrics (numpy batch engine)"
# Cost of a chunk of B runs of S steps in sim.batch: S * (STEP_COST_S + B * RUN_STEP_COST_S)
# (one core of this machine: 0.93 s CPU for 2000 steps at B = 1, 2.03 s at B = 256).
STEP_COST_S = 5e-4
RUN_STEP_COST_S = 2e-6
RUN_BYTES = 50_000  # memory of a run in a batch, plus ROW_BYTES per logged row
ROW_BYTES = 250
CHUNK_MEMORY_BYTES = 512 * 2**20  # per chunk, so per worker
MAX_CHUNK = 512
MIN_CHUNK_S = 1.0
RETRIES = 2  # resubmissions of a chunk whose worker died (Dask: retries= of submit)
MAX_CONFIGS = 100_000
CONNECT_TIMEOUT_S = 20  # to reach a Dask scheduler
WORKERS_TIMEOUT_S = 120  # for a first worker to join it (chunks are sized by the workers)


# ---------------------------------------------------------------------------------------
# Evaluating runs


def evaluate_chunk(params_list: Sequence[SimParams], progress=None) -> list[Result]:
    """The unit of work sent to a worker process or a Dask worker: one chunk of runs, in one
    batch of sim.batch (a metrics dict per run, or the error text of a run that faulted).

    Module-level and importable (`sim.sweep.evaluate_chunk`), so workers that run the
    project's image or venv unpickle it by reference. A numerical fault is that run's error
    text (sim.batch); should the batch raise instead, its halves are run apart until the run
    that raises is alone, and that run's row gets the exception's text. `progress`: the
    batch's hook (`sim.batch.batch_metrics`), fraction of its steps done.
    """
    params_list = list(params_list)
    try:
        if progress is None:
            return batch_metrics(params_list)
        return batch_metrics(params_list, progress=progress)
    except Exception as error:
        if len(params_list) == 1:
            return [f"{type(error).__name__}: {error}"]
    half = len(params_list) // 2
    return evaluate_chunk(params_list[:half]) + evaluate_chunk(params_list[half:])


def metric_names() -> tuple[str, ...]:
    """The keys of `sim.metrics.metrics`, in its order."""
    return METRIC_NAMES


def available_cores() -> int:
    """The cores this process may use (its CPU affinity), not the machine's count."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def chunk_size(params_list: Sequence[SimParams], workers: int) -> int:
    """Runs per chunk (one batch of sim.batch) from the cost model above.

    A batch costs about the same per step whatever its size up to a few hundred runs, so
    chunks are as large as memory (CHUNK_MEMORY_BYTES, MAX_CHUNK) allows, in a multiple of
    `workers` chunks of equal size so that the workers finish together; and, when the runs
    are short, large enough for MIN_CHUNK_S of work.
    """
    n = len(params_list)
    if not n:
        return 1
    steps = sum(p.duration / p.dt for p in params_list) / n
    rows = sum(p.duration / p.dt / p.log_every for p in params_list) / n
    cap = max(1, min(MAX_CHUNK, int(CHUNK_MEMORY_BYTES // (RUN_BYTES + rows * ROW_BYTES))))
    workers = max(workers, 1)
    size = math.ceil(n / (workers * math.ceil(n / (workers * cap))))
    per_run_s = MIN_CHUNK_S / max(steps, 1.0) - STEP_COST_S
    floor = math.ceil(per_run_s / RUN_STEP_COST_S) if per_run_s > 0 else 1
    return max(1, min(n, cap, max(size, floor)))


def _chunk_error(error: BaseException) -> str:
    return f"chunk failed: {type(error).__name__}: {error}"


Deliver = Callable[[list[int], list[Result]], None]


_CHUNK_FRACTIONS: Any = None  # in a local worker: the shared fraction done of each chunk
POLL_S = 0.5  # the parent reads the chunks' fractions this often


def _init_worker(fractions: Any = None) -> None:
    """Worker initializer: Ctrl-C goes to the whole process group; only the parent acts.
    `fractions`: a shared array, one slot per chunk, for the fraction of its steps done."""
    global _CHUNK_FRACTIONS
    _CHUNK_FRACTIONS = fractions
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _local_chunk(slot: int, params_list: Sequence[SimParams]) -> list[Result]:
    """evaluate_chunk in a local worker, its progress into slot `slot` of the shared array."""
    fractions = _CHUNK_FRACTIONS

    def progress(fraction: float) -> None:
        fractions[slot] = fraction

    return evaluate_chunk(params_list, progress if fractions is not None else None)


class _LocalPool:
    """Worker processes on this machine (forkserver: no fork of a threaded parent)."""

    def __init__(self, workers: int | None):
        self.workers = workers or available_cores()
        self.where = f"{self.workers} local worker process{'es' if self.workers > 1 else ''}"
        self._pool: ProcessPoolExecutor | None = None

    def _new_pool(self, fractions) -> ProcessPoolExecutor:
        self._pool = ProcessPoolExecutor(
            self.workers, self._context, initializer=_init_worker, initargs=(fractions,)
        )
        return self._pool

    def run(
        self,
        chunks: list[list[int]],
        params: Sequence[SimParams],
        deliver: Deliver,
        in_flight: Callable[[float], None] | None = None,
    ) -> None:
        """`in_flight(runs)`: the runs of the unfinished chunks times the fraction of their
        steps done, every POLL_S and before each `deliver`."""
        import multiprocessing

        self._context = multiprocessing.get_context("forkserver")
        self._context.set_forkserver_preload(["sim.sweep"])
        fractions = self._context.Array("d", len(chunks), lock=False)
        todo = dict(enumerate(chunks))

        def report() -> None:
            if in_flight is not None:
                in_flight(sum(min(max(fractions[c], 0.0), 1.0) * len(todo[c]) for c in todo))

        for attempt in range(RETRIES + 1):
            pool = self._new_pool(fractions)
            futures = {pool.submit(_local_chunk, c, [params[i] for i in todo[c]]): c for c in todo}
            broken: BaseException | None = None
            pending = set(futures)
            while pending:
                finished, pending = wait(pending, timeout=POLL_S, return_when=FIRST_COMPLETED)
                for future in finished:
                    c = futures[future]
                    try:
                        results = future.result()
                    except BrokenProcessPool as error:  # a worker died: resubmit what is left
                        broken = error
                        continue
                    except Exception as error:
                        results = [_chunk_error(error)] * len(todo[c])
                    indices = todo.pop(c)
                    report()
                    deliver(indices, results)
                report()
            pool.shutdown()
            self._pool = None
            if not todo:
                return
            if attempt == RETRIES:
                for c in list(todo):
                    deliver(todo.pop(c), [_chunk_error(broken)] * len(chunks[c]))

    def close(self, abort: bool) -> None:
        """On abort (Ctrl-C): cancel what is queued and stop the runs in progress."""
        pool, self._pool = self._pool, None
        if pool is None:
            return
        processes = list((getattr(pool, "_processes", None) or {}).values())
        pool.shutdown(wait=not abort, cancel_futures=True)
        if abort:
            for process in processes:
                process.terminate()
            for process in processes:
                process.join(5)


def connect(address: str):
    """A `distributed.Client` of the scheduler at `address`, or ExecutionError saying why not."""
    from distributed import Client

    if problem := address_problem(address):
        raise ExecutionError(problem)
    try:
        return Client(address, timeout=f"{CONNECT_TIMEOUT_S}s", set_as_default=False)
    except (OSError, TimeoutError, ValueError) as error:
        raise ExecutionError(f"cannot reach the Dask scheduler at {address}: {error}") from None


def worker_threads(scheduler_info: dict) -> int:
    """The worker threads a scheduler reports (`Client.scheduler_info()`)."""
    return sum(w.get("nthreads", 1) for w in scheduler_info.get("workers", {}).values())


class _DaskCluster:
    """Chunks submitted to an existing Dask distributed scheduler, streamed back as done."""

    def __init__(self, cluster):
        """`cluster`: a scheduler address (connected here, closed at the end) or a
        `distributed.Client` the caller owns (left open, for many calls in a row)."""
        self._own = isinstance(cluster, str)
        self.client = connect(cluster) if self._own else cluster
        info = self.client.scheduler_info()
        if not info.get("workers"):  # e.g. an adaptive cluster still starting its workers
            print(f"  waiting up to {WORKERS_TIMEOUT_S} s for a Dask worker", flush=True)
            try:
                self.client.wait_for_workers(1, timeout=WORKERS_TIMEOUT_S)
            except TimeoutError:
                self.close(abort=False)
                raise ExecutionError(f"no Dask worker joined {cluster}") from None
            info = self.client.scheduler_info()
        self.workers = worker_threads(info)
        address = info.get("address", cluster if self._own else "?")
        self.where = f"Dask cluster {address} ({self.workers} worker threads)"
        self._futures: list = []

    def run(
        self, chunks: list[list[int]], params: Sequence[SimParams], deliver: Deliver, in_flight=None
    ) -> None:
        """Progress per chunk only: `in_flight` is not called (no shared memory with Dask
        workers)."""
        from distributed import as_completed as dask_completed

        token = uuid.uuid4().hex[:8]
        futures = {}
        for c, indices in enumerate(chunks):
            future = self.client.submit(
                evaluate_chunk,
                [params[i] for i in indices],
                key=f"auv-sweep-{token}-{c}",
                pure=False,
                retries=RETRIES,
            )
            futures[future] = c
        self._futures = list(futures)
        for future in dask_completed(self._futures, loop=self.client.loop):
            c = futures[future]
            if future.status == "finished":
                results = future.result()
            else:  # raised RETRIES + 1 times, or cancelled / lost with the scheduler
                error = future.exception() if future.status == "error" else None
                error = error or RuntimeError(f"its task was {future.status}")
                results = [_chunk_error(error)] * len(chunks[c])
            deliver(chunks[c], results)
        self._futures = []

    def close(self, abort: bool) -> None:
        if abort and self._futures:
            self.client.cancel(self._futures)
        if self._own:
            self.client.close()


_HOST = re.compile(r"^(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9]([A-Za-z0-9.-]*[A-Za-z0-9])?)$")


def address_problem(address: str) -> str | None:
    """Why `address` is not a Dask scheduler address (tcp://HOST:PORT, tls://HOST:PORT or
    HOST:PORT), or None: checked before any connection is tried."""
    form = "expected tcp://HOST:PORT, tls://HOST:PORT or HOST:PORT, e.g. tcp://10.0.0.5:8786"
    scheme, sep, rest = address.partition("://")
    if not sep:
        scheme, rest = "tcp", address
    if scheme not in ("tcp", "tls"):
        return f"--cluster {address}: the scheme {scheme}:// is not supported ({form})"
    host, colon, port = rest.rpartition(":")
    if not colon or not host:
        return f"--cluster {address}: no port ({form})"
    if not port.isdigit() or not 0 < int(port) < 65536:
        return f"--cluster {address}: the port {port!r} is not a number in 1..65535 ({form})"
    if not _HOST.match(host):
        return f"--cluster {address}: {host!r} is not a host name or address ({form})"
    return None


class ExecutionError(RuntimeError):
    """The executor could not start (e.g. no scheduler at the given address)."""


@dataclass
class Execution:
    """How a set of runs was executed (for the log line and sweep.json)."""

    where: str
    workers: int
    chunk: int
    chunks: int
    wall_s: float = 0.0


def execute(
    params_list: Sequence[SimParams],
    deliver: Deliver,
    *,
    workers: int | None = None,
    cluster=None,
    chunk: int | None = None,
    progress: Progress | None = None,
    started: Callable[[Execution], None] | None = None,
) -> Execution:
    """Evaluate `params_list` in chunks; `deliver(indices, results)` as each chunk finishes
    (in completion order). KeyboardInterrupt cancels the pending chunks, stops the pool or
    closes the client, and propagates; what was delivered stays delivered."""
    backend = _DaskCluster(cluster) if cluster else _LocalPool(workers)
    n = len(params_list)
    size = min(chunk or chunk_size(params_list, backend.workers), max(n, 1))
    chunks = [list(range(i, min(i + size, n))) for i in range(0, n, size)]
    info = Execution(backend.where, backend.workers, size, len(chunks))
    done = 0
    flying = 0.0  # runs in flight times the fraction of their steps done
    shown = 0.0
    start = time.perf_counter()

    def report(chunk_done: bool) -> None:
        nonlocal shown
        if progress is not None:
            value = max(shown, done + flying)  # a resubmitted chunk starts again at 0
            if value > shown or chunk_done:
                shown = value
                progress(done if value == done else value, n)

    def in_flight(runs: float) -> None:
        nonlocal flying
        flying = runs
        report(False)

    def counted(indices: list[int], results: list[Result]) -> None:
        nonlocal done
        deliver(indices, results)
        done += len(indices)
        report(True)

    aborted = True
    try:
        if started is not None:
            started(info)
        if progress is not None:
            progress(0, n)
        if chunks:
            backend.run(chunks, params_list, counted, in_flight)
        aborted = False
    finally:
        backend.close(abort=aborted)
        info.wall_s = time.perf_counter() - start
    return info


def evaluate(
    params_list: Sequence[SimParams],
    workers: int | None = None,
    cluster=None,
    progress: Progress | None = None,
    chunk: int | None = None,
) -> list[Result]:
    """Evaluate runs with the sweep's chunked executor; one result per params, in order.

    Each result is the `sim.metrics.metrics` dict of that run (what `auv-sim run` with the
    same params gives, to about 1e-13 relative: a chunk is one batch of sim.batch) or, for a
    run that faulted, its error text (a str). The same params and chunks give the same bits
    on any executor.

    - `workers`: local worker processes (default: every core this process may use);
    - `cluster`: a Dask scheduler address such as "tcp://10.0.0.5:8786", or a connected
      `distributed.Client` (kept open: connect once for many calls); `workers` is then
      ignored, chunks run on the cluster's workers and are run again if one is lost;
    - `progress(done, total)`: called with the number of runs finished (an int) after each
      chunk, and, on local workers, every POLL_S during chunks with the runs finished plus
      the fraction done of the runs in flight (a float; never decreasing) (e.g. a
      `ConsoleProgress`);
    - `chunk`: runs per chunk (default: `chunk_size`, from the cost and memory estimate).

    Local workers are started by multiprocessing's forkserver, which imports the caller's
    main module: call this from a module or under `if __name__ == "__main__":`.
    Ctrl-C (KeyboardInterrupt) stops the workers and propagates. Raises ExecutionError if
    the cluster cannot be reached.
    """
    results: list[Result | None] = [None] * len(params_list)

    def deliver(indices: list[int], chunk_results: list[Result]) -> None:
        for i, result in zip(indices, chunk_results, strict=True):
            results[i] = result

    execute(params_list, deliver, workers=workers, cluster=cluster, chunk=chunk, progress=progress)
    return results  # type: ignore[return-value]


# ---------------------------------------------------------------------------------------
# Progress


class ConsoleProgress:
    """A `progress(done, total)` callback: a rich bar (runs, runs/s, ETA) on a terminal,
    plain lines every `every_s` seconds otherwise. Use it as a context manager."""

    def __init__(self, label: str = "sweep", stream=None, every_s: float = 5.0):
        self.label = label
        self.stream = stream if stream is not None else sys.stderr
        self.every_s = every_s
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self._bar = None
        self._task = None
        self._start = time.monotonic()
        self._last_line = -math.inf

    def __enter__(self) -> ConsoleProgress:
        self._start = time.monotonic()
        if self.tty:
            from rich.console import Console
            from rich.progress import (
                BarColumn,
                MofNCompleteColumn,
                Progress,
                TextColumn,
                TimeElapsedColumn,
                TimeRemainingColumn,
            )

            self._bar = Progress(
                TextColumn("{task.description}"),
                BarColumn(),
                MofNCompleteColumn(),
                TextColumn("runs"),
                TextColumn("{task.fields[rate]}"),
                TextColumn("ETA"),
                TimeRemainingColumn(),
                TextColumn("elapsed"),
                TimeElapsedColumn(),
                console=Console(file=self.stream),
            )
            self._bar.start()
        return self

    def __exit__(self, *exc) -> None:
        if self._bar is not None:
            self._bar.stop()

    def __call__(self, done: float, total: int) -> None:
        """`done`: runs finished, plus the fraction done of the runs in flight (local workers
        report it during a chunk); runs/s and the ETA are taken from it."""
        elapsed = time.monotonic() - self._start
        rate = done / elapsed if elapsed > 0 else 0.0
        if self._bar is not None:
            if self._task is None:
                self._task = self._bar.add_task(self.label, total=total, rate="")
            self._bar.update(self._task, completed=done, total=total, rate=f"{rate:.2f} runs/s")
            return
        now = time.monotonic()
        if done < total and done and now - self._last_line < self.every_s:
            return
        self._last_line = now
        eta = (total - done) / rate if rate > 0 else math.inf
        shown = f"{eta:.0f} s" if math.isfinite(eta) else "-"
        pct = 100 * done / total if total else 100
        self.stream.write(
            f"{self.label}: {math.floor(done)}/{total} runs ({pct:.0f} %), {rate:.2f} runs/s, "
            f"ETA {shown}\n"
        )
        self.stream.flush()


# ---------------------------------------------------------------------------------------
# Sweep files


class SweepError(ConfigError):
    """An invalid sweep file or expanded configuration; `problems` has one line each."""

    def __init__(self, source: str, problems: list[str]):
        super().__init__(source, problems)
        self.args = (f"invalid sweep {source}:\n  " + "\n  ".join(problems),)


_DISTRIBUTIONS = ("uniform", "log_uniform", "choice")


class _RandomSection(BaseModel):
    model_config = ConfigDict(extra="allow")
    samples: int = Field(ge=1, le=MAX_CONFIGS, description="configurations drawn")
    seed: int = Field(0, ge=0, le=2**63 - 1, description="seed of the draws")


class _ReportSection(BaseModel):
    model_config = ConfigDict(extra="forbid")
    metric: str = "range_max_abs_error_m"


class _SweepFile(BaseModel):
    model_config = ConfigDict(extra="forbid")
    name: str | None = None
    description: str = ""
    scenario: str = "paper"
    seeds: int = Field(10, ge=1, le=1_000_000)
    seed0: int = Field(0, ge=0, le=2**31 - 1)
    overrides: dict[str, Any] = {}
    grid: dict[str, Any] = {}
    random: _RandomSection | None = None
    report: _ReportSection = _ReportSection()


def _schema_problems(error: ValidationError) -> list[str]:
    def allowed(loc: tuple) -> Iterable[str]:
        return (_SweepFile if len(loc) == 1 else _ReportSection).model_fields

    return field_problems(error, allowed)


@dataclass(frozen=True)
class Axis:
    """One swept field: `path` (dotted, optionally with a component index, e.g.
    "current.v_n[1]"), `kind` ("grid" or "random") and its values (a grid's values, or one
    draw per random sample)."""

    path: str
    kind: str
    values: tuple
    bounds: tuple = ()  # a random axis's (lo, hi): what is checked against the field's range

    @property
    def width(self) -> int:
        first = self.values[0]
        if isinstance(first, tuple) and all(_is_number(v) for v in first):
            return len(first)
        return 0  # one column

    @property
    def columns(self) -> tuple[str, ...]:
        if self.width:
            return tuple(f"{self.path}[{i}]" for i in range(self.width))
        return (self.path,)

    def cells(self, value: Any) -> list[str]:
        if self.width:
            return [_cell(v) for v in value]
        return [_cell(value)]


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _cell(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, int | str):
        return str(v)
    return json.dumps(v)


@dataclass(frozen=True)
class Configuration:
    id: int
    values: dict[str, Any]  # axis path -> value
    params: SimParams  # its seed is replaced by each run's

    @property
    def label(self) -> str:
        return ", ".join(f"{k}={_short(v)}" for k, v in self.values.items()) or "base"


def _short(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, tuple | list):
        return "[" + ", ".join(_short(x) for x in v) + "]"
    return str(v)


@dataclass(frozen=True)
class RunSpec:
    run: int  # row of runs.csv: config * len(seeds) + seed index
    config: int
    seed: int
    params: SimParams


@dataclass(frozen=True)
class Sweep:
    name: str
    source: str
    scenario: str
    axes: tuple[Axis, ...]
    configs: tuple[Configuration, ...]
    seeds: tuple[int, ...]
    metric: str = "range_max_abs_error_m"

    def runs(self) -> list[RunSpec]:
        """Every run, seed-major (all configurations on seed 0, then seed 1, ...): a sweep
        stopped early has the same first seeds for every configuration."""
        n = len(self.seeds)
        return [
            RunSpec(c.id * n + k, c.id, seed, dataclasses.replace(c.params, seed=seed))
            for k, seed in enumerate(self.seeds)
            for c in self.configs
        ]

    @property
    def grid_axes(self) -> tuple[Axis, ...]:
        return tuple(a for a in self.axes if a.kind == "grid")

    @property
    def columns(self) -> tuple[str, ...]:
        return tuple(col for a in self.axes for col in a.columns)

    def cells(self, config: Configuration) -> list[str]:
        return [cell for a in self.axes for cell in a.cells(config.values[a.path])]


def _flatten(table: dict[str, Any], data: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """{"gains": {"k_p": [..]}} and {"gains.k_p": [..]} both -> {"gains.k_p": [..]}: a table
    is descended into while its path names a section of the scenario (`data`) or nothing
    known; under a field's name it is that field's value (e.g. a distribution)."""
    out: dict[str, Any] = {}
    for key, value in table.items():
        path = f"{prefix}{key}"
        if isinstance(value, dict) and _is_section_or_unknown(path, data):
            out.update(_flatten(value, data, path + "."))
        else:
            out[path] = value
    return out


def _is_section_or_unknown(path: str, data: dict[str, Any]) -> bool:
    node: Any = data
    for part in _split(path)[0]:
        if not isinstance(node, dict) or part not in node:
            return True
        node = node[part]
    return isinstance(node, dict)


def _split(path: str) -> tuple[list[str], int | None]:
    """ "current.v_n[1]" -> (["current", "v_n"], 1)."""
    index = None
    if path.endswith("]") and "[" in path:
        path, _, rest = path.partition("[")
        try:
            index = int(rest[:-1])
        except ValueError:
            index = -1
    return path.split("."), index


def _check_path(path: str, data: dict[str, Any]) -> str | None:
    """Why `path` is not a field of the scenario, or None."""
    parts, index = _split(path)
    node: Any = data
    for depth, part in enumerate(parts):
        if not isinstance(node, dict) or part not in node:
            where = ".".join(parts[:depth]) or "the scenario"
            allowed = ", ".join(node) if isinstance(node, dict) else ""
            return f"no field {part!r} in {where}; allowed: {allowed}"
        node = node[part]
    if isinstance(node, dict):
        return f"{'.'.join(parts)} is a section; name one of its fields: {', '.join(node)}"
    if parts == ["seed"]:
        return "the seeds come from `seeds` and `seed0` (common to all configurations)"
    if index is not None and not (isinstance(node, tuple | list) and 0 <= index < len(node)):
        return f"component [{index}]: {'.'.join(parts)} has no such component"
    return None


def _with(data: dict[str, Any], values: dict[str, Any]) -> dict[str, Any]:
    """`data` with the dotted paths set; `data` itself is unchanged (only the tables along
    each path are copied: a deep copy per configuration cost 5x its validation)."""
    out = dict(data)
    for path, value in values.items():
        parts, index = _split(path)
        node = out
        for part in parts[:-1]:
            node[part] = dict(node[part])
            node = node[part]
        if index is None:
            node[parts[-1]] = value
        else:
            vector = list(node[parts[-1]])
            vector[index] = value
            node[parts[-1]] = tuple(vector)
    return out


def _grid_axis(path: str, spec: Any) -> Axis | str:
    """A grid axis from a list of values or {linspace = [start, stop, count]}, or the problem."""
    if isinstance(spec, dict) and set(spec) == {"linspace"}:
        args = spec["linspace"]
        if (
            isinstance(args, list)
            and len(args) == 3
            and all(_is_number(v) for v in args)
            and isinstance(args[2], int)
            and args[2] >= 1
        ):
            values = np.linspace(args[0], args[1], args[2])
            return Axis(path, "grid", tuple(float(f"{v:.12g}") for v in values))
        return f"grid.{path} = {spec!r}: linspace takes [start, stop, count]"
    if not isinstance(spec, list) or not spec:
        return f"grid.{path} = {spec!r}: a grid axis is a non-empty list of values"
    return Axis(path, "grid", tuple(_frozen(v) for v in spec))


def _frozen(v: Any) -> Any:
    return tuple(_frozen(x) for x in v) if isinstance(v, list) else v


def _random_axis(path: str, spec: Any, samples: int, seed: int, index: int) -> Axis | str:
    """A random axis: one draw per sample, from its own stream (the sweep seed, the axis's
    place in the file), so the same file gives the same draws; or the problem."""
    rule = "a random axis is {uniform = [lo, hi]}, {log_uniform = [lo, hi]} or {choice = [...]}"
    bad = f"random.{path} = {spec!r}: {rule}"
    if not (isinstance(spec, dict) and len(spec) == 1 and next(iter(spec)) in _DISTRIBUTIONS):
        return bad
    kind, args = next(iter(spec.items()))
    gen = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(index,)))
    if kind == "choice":
        if not isinstance(args, list) or not args:
            return bad
        picks = gen.integers(len(args), size=samples)
        return Axis(path, "random", tuple(_frozen(args[i]) for i in picks))
    if not (isinstance(args, list) and len(args) == 2):
        return bad
    try:
        lo, hi = (np.asarray(a, dtype=float) for a in args)
    except (TypeError, ValueError):
        return bad
    if lo.shape != hi.shape or lo.ndim > 1 or not np.all(lo <= hi):
        return f"random.{path} = {spec!r}: lo and hi need the same shape and lo <= hi"
    if kind == "log_uniform" and not np.all(lo > 0):
        return f"random.{path} = {spec!r}: log_uniform needs 0 < lo <= hi"
    if kind == "log_uniform":
        draws = np.exp(gen.uniform(np.log(lo), np.log(hi), size=(samples, *lo.shape)))
    else:
        draws = gen.uniform(lo, hi, size=(samples, *lo.shape))
    values = [row.tolist() for row in draws]
    bounds = (lo.tolist(), hi.tolist())
    if lo.ndim:
        return Axis(path, "random", tuple(map(tuple, values)), tuple(map(tuple, bounds)))
    return Axis(path, "random", tuple(values), bounds)


def _read_sweep_file(path: Path) -> dict[str, Any]:
    try:
        return read_table(path)  # the scenario files' reader: same formats, same errors
    except ConfigError as error:
        raise SweepError(str(path), error.problems) from None


def _axis_problems(axes: list[Axis], data: dict[str, Any], source: str) -> list[str]:
    """Each swept value checked alone against the base: the field, the value and the rule
    (for a uniform draw its bounds, so every draw is in range)."""
    problems = []
    for axis in axes:
        field = ".".join(_split(axis.path)[0])
        for note, value in _checks(axis):
            try:
                validate(_with(data, {axis.path: value}), source)
            except ConfigError as error:
                for p in error.problems:
                    named = p.startswith((field + " ", field + "."))
                    shown = "" if named else f"{axis.path} = {_short(value)}: "
                    problems.append(f"{axis.kind}{note}: {shown}{p}")
                break
    return problems


def _checks(axis: Axis) -> list[tuple[str, Any]]:
    """(note, value) to validate for an axis: a grid's values, a draw's bounds or choices."""
    if axis.kind == "grid":
        checks = [("", v) for v in axis.values]
    elif axis.bounds:
        checks = [(" (the low bound)", axis.bounds[0]), (" (the high bound)", axis.bounds[1])]
    else:
        checks = [(" (a choice)", v) for v in axis.values]
    unique = {repr(c): c for c in checks}
    return list(unique.values())


def load_sweep(
    path: str | Path,
    seeds: int | None = None,
    seed0: int | None = None,
    duration: float | None = None,
) -> Sweep:
    """A sweep file (TOML, JSON or YAML), validated and expanded into configurations.

    `seeds`, `seed0` and `duration` override the file's. Raises SweepError (a ConfigError)
    naming every bad field, value and rule, or, for an expanded configuration that does not
    validate, its id, its values and the problem."""
    path = Path(path)
    source = str(path)
    if not path.is_file():
        raise SweepError(source, ["no such file"])
    raw = _read_sweep_file(path)
    try:
        spec = _SweepFile.model_validate(raw)
    except ValidationError as error:
        raise SweepError(source, _schema_problems(error)) from None
    n_seeds = seeds if seeds is not None else spec.seeds
    first = seed0 if seed0 is not None else spec.seed0
    scenario = _base_scenario(spec.scenario, path.parent)
    data = to_dict(scenario.params)
    problems: list[str] = []
    overrides = _flatten(spec.overrides, data)
    if duration is not None:
        overrides["duration"] = duration
    for key in overrides:
        if why := _check_path(key, data):
            problems.append(f"overrides.{key}: {why}")
    axes, axis_problems = _axes(spec, data)
    problems += axis_problems
    if first + n_seeds - 1 > 2**31 - 1:
        problems.append(
            f"seed0 + seeds - 1 = {first + n_seeds - 1}: above the largest seed 2**31-1"
        )
    if problems:
        raise SweepError(source, problems)
    data = _with(data, overrides)
    try:
        validate(data, source)
    except ConfigError as error:
        raise SweepError(source, [f"overrides: {p}" for p in error.problems]) from None
    if problems := _axis_problems(axes, data, source):
        raise SweepError(source, problems)
    configs = _expand(axes, data, source, spec.random.samples if spec.random else 0)
    metric_choice = spec.report.metric
    if metric_choice not in report_metrics():
        allowed = ", ".join(report_metrics())
        raise SweepError(source, [f"report.metric = {metric_choice!r}: allowed are {allowed}"])
    return Sweep(
        name=spec.name or path.stem,
        source=source,
        scenario=spec.scenario,
        axes=tuple(axes),
        configs=configs,
        seeds=tuple(range(first, first + n_seeds)),
        metric=metric_choice,
    )


def report_metrics() -> tuple[str, ...]:
    """What a heat map and the printed table can show: each metric's median over the seeds,
    or the fractions of `summary_statistics`."""
    return (*metric_names(), "within_0.5m_fraction", "converged_fraction")


def _base_scenario(name: str, folder: Path):
    if name in PRESETS:
        return load(name)
    candidate = Path(name)
    if not candidate.is_absolute() and (folder / candidate).is_file():
        candidate = folder / candidate
    return load(str(candidate))


def _axes(spec: _SweepFile, data: dict[str, Any]) -> tuple[list[Axis], list[str]]:
    axes: list[Axis] = []
    problems: list[str] = []
    grid = _flatten(spec.grid, data)
    for path, values in grid.items():
        axis = _check_path(path, data) or _grid_axis(path, values)
        if isinstance(axis, Axis):
            axes.append(axis)
        else:
            problems.append(axis if axis.startswith("grid.") else f"grid.{path}: {axis}")
    if spec.random is not None:
        extra = _flatten(spec.random.model_extra or {}, data)
        if not extra:
            problems.append("random: name at least one field to draw, e.g. "
                            "sensors.sigma_xyz = {uniform = [0.1, 1.0]}")  # fmt: skip
        for index, (path, dist) in enumerate(extra.items()):
            axis = _check_path(path, data) or _random_axis(
                path, dist, spec.random.samples, spec.random.seed, index
            )
            if isinstance(axis, Axis):
                axes.append(axis)
            else:
                problems.append(axis if axis.startswith("random.") else f"random.{path}: {axis}")
    problems += _overlaps([a.path for a in axes])
    n_configs = math.prod(len(a.values) for a in axes if a.kind == "grid") * (
        spec.random.samples if spec.random else 1
    )
    if n_configs > MAX_CONFIGS:
        problems.append(f"{n_configs} configurations: at most {MAX_CONFIGS}")
    return axes, problems


def _overlaps(paths: list[str]) -> list[str]:
    problems = []
    for a, b in itertools.combinations(paths, 2):
        (field_a, index_a), (field_b, index_b) = _split(a), _split(b)
        if field_a == field_b and (index_a is None or index_b is None or index_a == index_b):
            problems.append(f"{a} and {b}: the same field is swept twice")
    return problems


def _expand(axes: list[Axis], data: dict[str, Any], source: str, samples: int):
    grid = [a for a in axes if a.kind == "grid"]
    random = [a for a in axes if a.kind == "random"]
    configs: list[Configuration] = []
    problems: list[str] = []
    failing = 0
    points = itertools.product(*(range(len(a.values)) for a in grid))
    for point in points:
        for sample in range(samples or 1):
            values = {a.path: a.values[i] for a, i in zip(grid, point, strict=True)}
            values.update({a.path: a.values[sample] for a in random})
            values = {a.path: values[a.path] for a in axes}  # file order
            config = Configuration(len(configs), values, None)  # type: ignore[arg-type]
            try:
                params = validate(_with(data, values), source)
            except ConfigError as error:
                failing += 1
                if failing <= 10:
                    problems += [f"configuration {config.id} ({config.label}): {p}"
                                 for p in error.problems]  # fmt: skip
                params = None
            configs.append(dataclasses.replace(config, params=params))
    if problems:
        if failing > 10:
            problems.append(f"... {failing - 10} more configurations fail")
        raise SweepError(source, problems)
    return tuple(configs)


def monte_carlo(scenario: str, runs: int, seed0: int = 0, duration: float | None = None) -> Sweep:
    """The Monte Carlo of one scenario (a preset or a scenario file): seeds seed0.. seed0+runs-1."""
    base = load(scenario)
    data = to_dict(base.params)
    if duration is not None:
        data["duration"] = duration
    params = validate(data, "--duration")
    if runs < 1 or seed0 < 0 or seed0 + runs - 1 > 2**31 - 1:
        raise SweepError("--runs/--seed0", [f"--runs {runs} --seed0 {seed0}: seeds must be in "
                                            "0..2**31-1 and --runs at least 1"])  # fmt: skip
    return Sweep(
        name=base.name,
        source=scenario,
        scenario=scenario,
        axes=(),
        configs=(Configuration(0, {}, params),),
        seeds=tuple(range(seed0, seed0 + runs)),
    )


# ---------------------------------------------------------------------------------------
# runs.csv


class RunsTable:
    """runs.csv: rows appended and flushed as chunks finish; `finish()` rewrites the file
    sorted by run (atomically), so a finished sweep's file does not depend on timing."""

    def __init__(self, path: Path, sweep: Sweep, kept: dict[int, tuple[RunSpec, Result]]):
        """`kept`: the runs of an earlier runs.csv (--resume), written first."""
        self.path = path
        self.sweep = sweep
        self.metrics = metric_names()
        self.header = runs_header(sweep)
        self.rows: dict[int, tuple[RunSpec, Result]] = {}
        self._file = path.open("w", newline="", encoding="utf-8")
        self._csv = csv.writer(self._file, lineterminator="\n")
        self._csv.writerow(self.header)
        self.add(kept[run] for run in sorted(kept))

    @staticmethod
    def key_cells(sweep: Sweep, spec: RunSpec) -> list[str]:
        """The cells that name a run: run, config, seed and the configuration's values."""
        config = sweep.configs[spec.config]
        return [str(spec.run), str(spec.config), str(spec.seed), *sweep.cells(config)]

    def line(self, spec: RunSpec, result: Result) -> list[str]:
        if isinstance(result, str):
            figures, error = [""] * len(self.metrics), result
        else:
            figures, error = [_cell(float(result.get(m, math.nan))) for m in self.metrics], ""
        return [*self.key_cells(self.sweep, spec), *figures, error]

    def add(self, pairs: Iterable[tuple[RunSpec, Result]]) -> None:
        for spec, result in pairs:
            self.rows[spec.run] = (spec, result)
            self._csv.writerow(self.line(spec, result))
        self._file.flush()

    def finish(self) -> None:
        if not self._file.closed:
            self._file.close()
        buffer = io.StringIO()
        writer = csv.writer(buffer, lineterminator="\n")
        writer.writerow(self.header)
        for run_index in sorted(self.rows):
            writer.writerow(self.line(*self.rows[run_index]))
        write_atomic(self.path, buffer.getvalue().encode())

    def by_config(self) -> dict[int, list[Result]]:
        """Finished results per configuration, in seed order."""
        out: dict[int, list[Result]] = {c.id: [] for c in self.sweep.configs}
        for run_index in sorted(self.rows):
            spec, result = self.rows[run_index]
            out[spec.config].append(result)
        return out


def runs_header(sweep: Sweep) -> list[str]:
    return ["run", "config", "seed", *sweep.columns, *metric_names(), "error"]


def _flat(data: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in data.items():
        if isinstance(value, dict):
            out.update(_flat(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def sweep_identity(sweep: Sweep) -> dict[str, Any]:
    """What makes a sweep's runs the same runs (sweep.json's "identity", checked by --resume):
    the base scenario, the axes and their values, the seeds, the first configuration's params
    (duration and overrides included; its seed is each run's) and a hash of every expanded
    configuration's params."""
    configs = []
    for config in sweep.configs:
        data = to_dict(config.params)
        data.pop("seed", None)
        configs.append(data)
    digest = hashlib.sha256(json.dumps(configs, sort_keys=True, default=str).encode()).hexdigest()
    return json.loads(
        json.dumps(
            {
                "scenario": sweep.scenario,
                "axes": {a.path: list(a.values) for a in sweep.axes},
                "seeds": {"first": sweep.seeds[0], "count": len(sweep.seeds)},
                "config0": _flat(configs[0]),
                "params_sha256": digest,
            },
            default=str,
        )
    )


def check_identity(path: Path, sweep: Sweep, now: dict[str, Any] | None = None) -> None:
    """--resume: refuse (SweepError, saying what differs) unless sweep.json at `path` is of a
    sweep with this one's identity."""
    refuse = f"cannot resume from {path.parent}: "
    try:
        identity = json.loads(path.read_text(encoding="utf-8")).get("identity")
    except FileNotFoundError:
        problem = f"{path} is missing: runs.csv cannot be checked; run without --resume"
        raise SweepError(str(path), [refuse + problem]) from None
    except (ValueError, AttributeError) as error:
        raise SweepError(str(path), [refuse + f"{path} is not readable ({error})"]) from None
    if not isinstance(identity, dict):
        raise SweepError(str(path), [refuse + f"{path} does not say which sweep it is"])
    now = now if now is not None else sweep_identity(sweep)
    if identity == now:
        return
    problems = []

    def shown(v: Any) -> str:
        text = json.dumps(v)
        return text if len(text) <= 60 else text[:57] + "..."

    for key in ("scenario", "axes", "seeds"):
        if identity.get(key) != now[key]:
            problems.append(f"{key}: {shown(identity.get(key))} there, {shown(now[key])} now")
    before, after = identity.get("config0") or {}, now["config0"]
    swept = {path.split("[")[0] for path in now["axes"]}
    for field in sorted(set(before) | set(after)):
        if field not in swept and before.get(field) != after.get(field):
            problems.append(f"{field}: {shown(before.get(field))} there, "
                            f"{shown(after.get(field))} now")  # fmt: skip
    if not problems:
        problems.append("the expanded configurations' params differ")
    head = refuse + "its runs are of another sweep (run without --resume, or another --out):"
    raise SweepError(str(path), [head, *("  " + p for p in problems)])


def finished_runs(path: Path, sweep: Sweep) -> dict[int, tuple[RunSpec, Result]]:
    """The runs an earlier runs.csv of this same sweep holds (for --resume): every row whose
    run, configuration, seed and swept values are this sweep's. A row cut short by a crash
    and the rows of a chunk that failed as a whole ("chunk failed: ...") are left out, to be
    run again; a run that faulted is kept (it would fault again). Raises SweepError if the
    file is another sweep's."""
    specs = {spec.run: spec for spec in sweep.runs()}
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as error:
        problem = f"{path} is not a runs.csv (not UTF-8 text: {error}); move it away"
        raise SweepError(str(path), [problem]) from None
    if not text.endswith("\n"):
        text = text[: text.rfind("\n") + 1]  # the last line was being written
    reader = csv.reader(io.StringIO(text))
    header = next(reader, None)
    other = f"{path} is not from this sweep: "
    if header != runs_header(sweep):
        raise SweepError(str(path), [other + "its columns differ (another file, axes or metrics)"])
    n_key = 3 + len(sweep.columns)
    names = metric_names()
    kept: dict[int, tuple[RunSpec, Result]] = {}
    rows = _csv_rows(reader, path)
    for number, cells in enumerate(rows, start=2):
        if len(cells) != len(header):
            continue
        spec = specs.get(int(cells[0])) if cells[0].isdigit() else None
        if spec is None or cells[:n_key] != RunsTable.key_cells(sweep, spec):
            raise SweepError(str(path), [other + f"line {number} ({', '.join(cells[:n_key])}) "
                                         "is not a run of it"])  # fmt: skip
        error = cells[-1]
        if error.startswith("chunk failed:"):
            continue
        if error:  # a run that faulted: its metric cells are empty
            kept[spec.run] = (spec, error)
            continue
        try:
            figures = {m: float(c) for m, c in zip(names, cells[n_key:-1], strict=True)}
        except ValueError:
            raise SweepError(str(path), [f"{path} line {number}: a metric cell is not a number "
                                         "and the row has no error text"]) from None  # fmt: skip
        kept[spec.run] = (spec, figures)
    return kept


def _csv_rows(reader, path: Path) -> list[list[str]]:
    try:
        return list(reader)
    except csv.Error as error:
        raise SweepError(str(path), [f"{path} is not a runs.csv ({error})"]) from None


# ---------------------------------------------------------------------------------------
# The command


def add_arguments(p) -> None:
    """The `sweep` subcommand's arguments (sim/cli.py wires them in)."""
    p.add_argument("file", nargs="?", help="a sweep file (TOML/JSON/YAML); see README")
    p.add_argument("--scenario", help="Monte Carlo of a preset or scenario file (no sweep file)")
    p.add_argument("--runs", type=int, help="seeds per configuration (the file's; else 100)")
    p.add_argument("--seed0", type=int, help="first seed (default 0, or the file's)")
    p.add_argument("--duration", type=float, help="seconds (overrides the scenario)")
    p.add_argument("--out", default="sweep", help="output directory (default: sweep)")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--workers", type=int, help="local worker processes (default: all cores)")
    where.add_argument("--cluster", metavar="ADDRESS", help="Dask scheduler, tcp://HOST:8786")
    p.add_argument("--chunk", type=int, help="runs per chunk (default: from a cost estimate)")
    p.add_argument("--metric", help="metric of the heat map and table (default: the file's, "
                                     "else range_max_abs_error_m)")  # fmt: skip
    p.add_argument("--no-plot", action="store_true", help="skip sweep.png")
    p.add_argument(
        "--resume", action="store_true", help="keep the runs in OUT/runs.csv, run the rest"
    )


def _sweep_from(args) -> Sweep:
    if (args.file is None) == (args.scenario is None):
        raise SweepError("arguments", ["give either a sweep FILE or --scenario (not both)"])
    for flag in ("runs", "workers", "chunk"):
        value = getattr(args, flag)
        if value is not None and value < 1:
            raise SweepError("arguments", [f"--{flag} = {value}: must be at least 1"])
    if args.cluster is not None and (problem := address_problem(args.cluster)):
        raise SweepError("arguments", [problem])
    if args.file is not None:
        sweep = load_sweep(args.file, args.runs, args.seed0, args.duration)
    else:
        sweep = monte_carlo(args.scenario, args.runs or 100, args.seed0 or 0, args.duration)
    if args.metric is not None:
        if args.metric not in report_metrics():
            allowed = ", ".join(report_metrics())
            raise SweepError("--metric", [f"--metric {args.metric}: allowed are {allowed}"])
        sweep = dataclasses.replace(sweep, metric=args.metric)
    return sweep


OUTPUTS = ("runs.csv", "summary.csv", "sweep.png", "sweep.json")  # what a sweep writes


def remove_outputs(out: Path, names: Sequence[str]) -> list[str]:
    """Remove the files `names` (a command's own outputs) of an earlier run from `out`, and
    say so in one line; nothing else in `out` is touched."""
    removed = []
    for name in names:
        path = out / name
        if path.is_file() or path.is_symlink():
            path.unlink()
            removed.append(name)
    if removed:
        print(f"  removed the outputs of an earlier run in {out}: {', '.join(removed)}",
              flush=True)  # fmt: skip
    return removed


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised like Ctrl-C so that a stop keeps what finished (sweep and tune)."""


@contextlib.contextmanager
def sigterm_stops():
    """Within: SIGTERM raises Terminated (the previous handler comes back after)."""

    def on_sigterm(signum, frame) -> None:
        raise Terminated()

    previous = signal.signal(signal.SIGTERM, on_sigterm)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def stop_status(stop: KeyboardInterrupt) -> int:
    """The exit code of a stop: 143 after SIGTERM, 130 after Ctrl-C."""
    return 143 if isinstance(stop, Terminated) else 130


def command(args) -> int:
    """`auv-sim sweep`: 0 when every run finished (faulted runs included), 130 after Ctrl-C
    (143 after SIGTERM), with the finished runs kept and summarised."""
    sweep = _sweep_from(args)
    out = Path(args.out)
    specs = sweep.runs()
    print(f"sweep {sweep.name}: {len(sweep.configs)} configuration(s) x {len(sweep.seeds)} "
          f"seed(s) = {len(specs)} runs of {sweep.configs[0].params.duration:g} s")  # fmt: skip
    kept: dict[int, tuple[RunSpec, Result]] = {}
    identity = sweep_identity(sweep)
    if args.resume and (out / "runs.csv").is_file():
        check_identity(out / "sweep.json", sweep, identity)
        kept = finished_runs(out / "runs.csv", sweep)
        specs = [spec for spec in specs if spec.run not in kept]
        print(f"  resuming: {len(kept)} run(s) already in {out / 'runs.csv'}, {len(specs)} to run")
    table: RunsTable | None = None
    info: Execution | None = None

    def started(execution: Execution) -> None:  # connected: the outputs start now
        nonlocal info, table
        info = execution
        if not args.resume:
            remove_outputs(out, OUTPUTS)
        out.mkdir(parents=True, exist_ok=True)
        table = RunsTable(out / "runs.csv", sweep, kept)
        started_meta = {"name": sweep.name, "status": "running", "identity": identity}
        write_atomic(out / "sweep.json", (json.dumps(started_meta, indent=2) + "\n").encode())
        print(f"  on {execution.where}, {execution.chunks} chunk(s) of {execution.chunk} run(s);"
              f" engine: {ENGINE}", flush=True)  # fmt: skip

    def deliver(indices: list[int], results: list[Result]) -> None:
        table.add((specs[i], r) for i, r in zip(indices, results, strict=True))

    status = 0
    start = time.perf_counter()
    try:
        with sigterm_stops(), ConsoleProgress(f"sweep {sweep.name}") as progress:
            execute([s.params for s in specs], deliver, workers=args.workers,
                    cluster=args.cluster, chunk=args.chunk, progress=progress,
                    started=started)  # fmt: skip
    except ExecutionError as error:
        print(f"auv-sim: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as stop:
        status = stop_status(stop)
        finished = len(table.rows) if table else 0
        print(f"\nauv-sim: stopped; keeping the {finished} finished runs", file=sys.stderr)
    finally:
        if table is not None:
            table.finish()
    if table is not None:
        wall = time.perf_counter() - start
        ran = len(table.rows) - len(kept)
        _finish(sweep, table, out, info, wall, status, args.no_plot, ran, identity)
    return status


def _finish(sweep, table, out, info, wall, status, no_plot, ran, identity) -> None:
    from sim import sweep_report

    results = table.by_config()
    sweep_report.write_summary(out / "summary.csv", sweep, results)
    meta = {
        "name": sweep.name,
        "source": sweep.source,
        "scenario": sweep.scenario,
        "seeds": [sweep.seeds[0], sweep.seeds[-1]],
        "configs": [{"id": c.id, **c.values} for c in sweep.configs],
        "runs": len(sweep.configs) * len(sweep.seeds),
        "runs_finished": len(table.rows),
        "runs_faulted": sum(isinstance(r, str) for _, r in table.rows.values()),
        "engine": ENGINE,
        "executor": dataclasses.asdict(info) if info else None,
        "wall_time_s": wall,
        "status": {0: "complete", 130: "interrupted", 143: "terminated"}.get(status, "failed"),
        "identity": identity,
    }
    write_atomic(out / "sweep.json", (json.dumps(meta, indent=2, default=str) + "\n").encode())
    written = [out / "runs.csv", out / "summary.csv", out / "sweep.json"]
    if not no_plot and table.rows:
        sweep_report.write_figure(out / "sweep.png", sweep, results)
        written.append(out / "sweep.png")
    sweep_report.print_table(sweep, results)
    if info is not None and ran:
        print(f"  {ran} runs in {wall:.1f} s ({ran / wall:.2f} runs/s)")
    print("wrote " + ", ".join(str(p) for p in written))

"""Evaluating a session's gains over many seeds, in one background process for the console.

A researcher judges gains by distributions over many runs, not by one trace. An evaluation
runs the session's settings (gains, r_safe, the World tab) from t = 0 on seeds 0..N-1
beside the same settings with the scenario's default gains on the same seeds (common
random numbers: both meet the same divers, currents, model errors and sensor noise), with
the numpy batch engine `sim.batch.batch_metrics` (each run's result is that of
`sim.runner.run` alone). All the runs of a job go in one batch: the batch engine's cost per
step hardly grows with the number of runs (0.5 ms for 1 run, 0.65 ms for 100 on the
reference machine), so splitting a job into chunks would multiply its cost.

Process and threads:

- One worker process per server process (`ProcessPoolExecutor(max_workers=1)`,
  forkserver, started by the first evaluation, every thread niced by `WORKER_NICE`; under
  `auv-console --workers N` each console worker has its own), so an
  evaluation never runs in the server's process or on its scheduler thread, and the
  real-time sessions keep their core.
- A dispatcher thread hands the worker one job at a time from a first-in first-out line
  across sessions; at most `MAX_WAITING` jobs wait behind the running one, a press past
  that is refused with a message. Jobs whose session stopped checking in for `LEASE_S`
  (a closed tab) are dropped.
- Cancel: a waiting job is dropped; a running one stops within about a tenth of a second
  (the worker checks a shared flag every `CHECK_EVERY` steps, from `sim.batch`'s progress
  hook, and is killed and replaced if it has not stopped after `CANCEL_GRACE_S`); its
  result is discarded.
- A worker that dies fails only the job it ran (its session shows the error); the next
  job gets a fresh worker.
- Results are cached per (settings, seeds, duration), so the defaults of a scenario run
  once per seed set and duration.

Progress: runs advance in lock step, so they all finish together; the worker reports the
fraction of steps done, shown as run-equivalents (fraction x N). The figure and the
statistics are computed in the worker too: the server's process only stores strings.

The session's side (its GUI, on its own thread) polls `Job.status()`; nothing here touches
a session or viser.
"""

from __future__ import annotations

import base64
import contextlib
import io
import itertools
import math
import os
import signal
import threading
import time
from collections import OrderedDict, deque
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures import TimeoutError as FutureTimeout
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field, replace
from enum import Enum
from typing import Any

from console.apart import forkserver
from sim.params import GuidanceParams, SimParams
from sim.sweep_report import BAND_M, range_errors

Result = dict[str, float] | str  # a run's metrics, or the error text of a run that faulted

MAX_WAITING = 4  # jobs waiting behind the running one, across sessions
WORKER_NICE = 10  # added to the worker's niceness (the sessions stay at 0)
LEASE_S = 10.0  # a job whose session has not checked in for this long is dropped
CANCEL_GRACE_S = 2.0  # a cancelled job still running after this: its worker is replaced
POLL_S = 0.1  # dispatcher's progress and cancel polling period
CACHE_ENTRIES = 32
WORKER_DIED = (
    "the evaluation process stopped unexpectedly (it may have run out of memory); "
    "the console keeps running: press Evaluate to try again"
)
MAX_BATCH_ROWS = 1_000_000  # logged rows one batch holds (about 210 MB in the worker)

# Colours of the figure (the console's dark theme): the session's gains and the defaults.
CANDIDATE_COLOR = "#2bb3c0"
DEFAULTS_COLOR = "#ffb000"


_ALARMS = GuidanceParams()
ALARM_FIELDS = ("alarm_close_margin", "alarm_far_m", "alarm_contact_lost_s")


def evaluated(params: SimParams) -> SimParams:
    """What an evaluation of `params` depends on: seed, duration and the console's alarm
    thresholds (which no metric reads) set aside."""
    guidance = replace(params.guidance, **{f: getattr(_ALARMS, f) for f in ALARM_FIELDS})
    return replace(params, seed=0, duration=0.0, guidance=guidance)


class JobState(Enum):
    QUEUED = "queued"
    RUNNING = "running"
    DONE = "done"
    CANCELLED = "cancelled"
    FAILED = "failed"


@dataclass(frozen=True)
class EvalRequest:
    """What to evaluate: `candidate` (the session's settings) and `defaults` (the same with
    the scenario's default gains) on each seed, for `duration` s from t = 0."""

    candidate: SimParams
    defaults: SimParams
    seeds: tuple[int, ...]
    duration: float
    scenario: str = ""

    def runs(self, params: SimParams) -> list[SimParams]:
        return [replace(params, seed=s, duration=self.duration) for s in self.seeds]

    def key(self, params: SimParams) -> tuple:
        """Cache key of one side: the settings (seed and duration aside), seeds, duration."""
        return (evaluated(params), self.seeds, self.duration)


@dataclass(frozen=True)
class Outcome:
    """A finished evaluation: per-run results of both sides (in seed order), their
    `sim.sweep_report.summary_statistics`, the paired comparison and the figure (PNG)."""

    candidate: list[Result]
    defaults: list[Result]
    candidate_stats: dict[str, float]
    defaults_stats: dict[str, float]
    better: int  # seeds on which the candidate's range max error is lower
    worse: int
    png: bytes
    runs_computed: int  # runs simulated (the rest came from the cache)

    @property
    def png_data_url(self) -> str:
        return "data:image/png;base64," + base64.b64encode(self.png).decode()


@dataclass(frozen=True)
class JobStatus:
    """A consistent view of a job, for the GUI."""

    state: JobState
    progress: float  # 0..1 of the steps of the running batch
    place: int  # 1 = next in line (QUEUED only)
    outcome: Outcome | None
    error: str
    elapsed_s: float  # since the job started running (0 while queued)
    runs: int  # runs being simulated (both sides, less what the cache had)

    @property
    def in_flight(self) -> bool:
        return self.state in (JobState.QUEUED, JobState.RUNNING)


class Job:
    """One evaluation. Thread-safe: the dispatcher writes it, the session's GUI reads
    `status()`; `cancel()` and `touch()` may be called from any thread."""

    _ids = itertools.count(1)

    def __init__(self, request: EvalRequest, evaluator: Evaluator) -> None:
        self.id = next(Job._ids)
        self.request = request
        self._evaluator = evaluator
        self._lock = threading.Lock()
        self._state = JobState.QUEUED
        self._progress = 0.0
        self._place = 0
        self._outcome: Outcome | None = None
        self._error = ""
        self._runs = 0
        self._started = 0.0
        self._finished = 0.0
        self.cancel_reason = ""
        self.seen = time.monotonic()

    def status(self) -> JobStatus:
        with self._lock:
            end = self._finished or time.monotonic()
            elapsed = end - self._started if self._started else 0.0
            return JobStatus(
                self._state,
                self._progress,
                self._place,
                self._outcome,
                self._error,
                elapsed,
                self._runs,
            )

    @property
    def state(self) -> JobState:
        with self._lock:
            return self._state

    def touch(self) -> None:
        """The session is still there (called from its GUI refresh)."""
        self.seen = time.monotonic()

    def cancel(self, reason: str = "cancelled") -> None:
        self._evaluator.cancel(self, reason)

    def _update(self, **changes: Any) -> None:
        with self._lock:
            for name, value in changes.items():
                setattr(self, "_" + name, value)
            if changes.get("state") is JobState.RUNNING:
                self._started = time.monotonic()
            elif "state" in changes and self._started:
                self._finished = time.monotonic()


# ---------------------------------------------------------------------------------------
# The worker process


class _CancelledError(Exception):
    """Raised in the worker when its job was cancelled."""


_SHARED: Any = None  # in the worker: [job id running, fraction of steps done, job id to stop]


def _init_worker(shared: Any, nice: int) -> None:
    """Worker initializer: the shared progress array, no Ctrl-C (the console handles it),
    and a lower priority for every thread of the process (a numpy BLAS pool started at
    import keeps the niceness it had, so each thread is set, not only this one)."""
    global _SHARED
    _SHARED = shared
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    os.nice(nice)
    target = os.getpriority(os.PRIO_PROCESS, 0)
    with contextlib.suppress(OSError):
        for tid in os.listdir("/proc/self/task"):
            with contextlib.suppress(OSError, ValueError):
                if os.getpriority(os.PRIO_PROCESS, int(tid)) < target:
                    os.setpriority(os.PRIO_PROCESS, int(tid), target)


def _hook(job_id: int, steps_before: int, total_steps: int, steps: int):
    """`sim.batch`'s progress hook for one batch of the job: the fraction of the job's steps
    done into the shared array, and a cancel (the dispatcher's stop flag) raised from it."""

    def progress(fraction: float) -> None:
        _SHARED[1] = min((steps_before + fraction * steps) / max(total_steps, 1), 1.0)
        if int(_SHARED[2]) == job_id:
            raise _CancelledError

    return progress


def batches(runs: list[SimParams]) -> list[list[SimParams]]:
    """Runs split into the fewest even batches that keep at most MAX_BATCH_ROWS logged
    rows each (the batch engine holds every run's metric columns until its batch ends,
    about 210 bytes a row). A batch costs about the same per step whatever its size."""
    rows = sum(round(p.duration / p.dt) // p.log_every + 1 for p in runs)
    parts = max(1, math.ceil(rows / MAX_BATCH_ROWS))
    size = math.ceil(len(runs) / parts) if runs else 1
    return [runs[i : i + size] for i in range(0, len(runs), size)]


def _metrics_of(runs: list[SimParams], job_id: int) -> list[Result]:
    from sim.batch import batch_metrics

    parts = batches(runs)
    steps = [max(round(p.duration / p.dt) for p in part) for part in parts]
    results: list[Result] = []
    for i, part in enumerate(parts):
        results += batch_metrics(part, progress=_hook(job_id, sum(steps[:i]), sum(steps), steps[i]))
    return results


@dataclass(frozen=True)
class _Work:
    """What one job sends to the worker: the runs to simulate and what the cache had."""

    job_id: int
    candidate_runs: list[SimParams] | None  # None: cached (candidate_cached)
    defaults_runs: list[SimParams] | None  # None: cached, or the same as the candidate
    candidate_cached: list[Result] | None
    defaults_cached: list[Result] | None
    defaults_is_candidate: bool
    title: str


def work(job: _Work) -> Outcome:
    """The job in the worker process: simulate what is not cached (both sides in one
    batch), then statistics and the figure."""
    from sim.sweep_report import summary_statistics

    _SHARED[0], _SHARED[1] = job.job_id, 0.0
    runs = (job.candidate_runs or []) + (job.defaults_runs or [])
    results = _metrics_of(runs, job.job_id) if runs else []
    n_c = len(job.candidate_runs or [])
    candidate = results[:n_c] if job.candidate_runs is not None else job.candidate_cached
    if job.defaults_is_candidate:
        defaults = candidate
    elif job.defaults_runs is not None:
        defaults = results[n_c:]
    else:
        defaults = job.defaults_cached
    assert candidate is not None and defaults is not None
    better, worse = paired(candidate, defaults)
    png = render_figure(candidate, defaults, job.title, better, worse)
    return Outcome(
        candidate,
        defaults,
        summary_statistics(candidate),
        summary_statistics(defaults),
        better,
        worse,
        png,
        len(runs),
    )


def paired(candidate: Sequence[Result], defaults: Sequence[Result]) -> tuple[int, int]:
    """(seeds where the candidate's range max error is lower, where it is higher)."""
    c, d = range_errors(candidate), range_errors(defaults)
    return int((c < d).sum()), int((c > d).sum())


NONE_CONVERGED = "No seed converged on either side:\nlengthen the duration"


def render_figure(
    candidate: Sequence[Result],
    defaults: Sequence[Result],
    title: str,
    better: int,
    worse: int,
) -> bytes:
    """Two panels for the console's narrow column, on its dark theme: the CDF of the range
    max error after convergence of both sides, and the paired per-seed comparison."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    c_err, d_err = range_errors(candidate), range_errors(defaults)
    n = len(c_err)
    finite = np.concatenate([c_err[np.isfinite(c_err)], d_err[np.isfinite(d_err)]])
    top = max(float(finite.max()) * 1.08 if finite.size else 1.0, BAND_M * 1.3)
    style = {
        "figure.facecolor": "#1a1b1e",
        "axes.facecolor": "#222327",
        "axes.edgecolor": "#5c6670",
        "axes.labelcolor": "#c4ccd3",
        "text.color": "#e8edf1",
        "xtick.color": "#9aa7b0",
        "ytick.color": "#9aa7b0",
        "grid.color": "#3a3f45",
        "font.size": 8.5,
        "axes.titlesize": 9,
        "legend.fontsize": 7.5,
    }
    with plt.rc_context(style):
        fig, (ax1, ax2) = plt.subplots(
            2, 1, figsize=(3.4, 5.3), gridspec_kw={"height_ratios": (1.0, 1.15)}
        )
        for errors, color, label, ls in (
            (d_err, DEFAULTS_COLOR, "defaults", "--"),
            (c_err, CANDIDATE_COLOR, "session's gains", "-"),
        ):
            ok = np.sort(errors[np.isfinite(errors)])
            x = np.concatenate(([0.0], ok, [top]))
            y = np.concatenate(([0.0], np.arange(1, ok.size + 1) / n, [ok.size / n]))
            never = n - ok.size
            shown = f"{label}" + (f" ({never} not converged)" if never else "")
            ax1.step(x, y, where="post", color=color, lw=1.8, ls=ls, label=shown)
        ax1.axvspan(BAND_M, top, color="#ff4d4f", alpha=0.08, lw=0, label="beyond r_safe ± 0.5 m")
        ax1.axvline(BAND_M, color="#ff4d4f", lw=1.0, ls=":")
        ax1.set_xlim(0, top)
        ax1.set_ylim(0, 1.02)
        ax1.set_xlabel("range max |error| after convergence [m]")
        ax1.set_ylabel("fraction of seeds")
        ax1.set_title(title, loc="left")
        ax1.grid(True, lw=0.5)
        ax1.legend(loc="upper left", facecolor=style["axes.facecolor"], edgecolor="none")
        if not finite.size:  # else two empty panels, one cross in a corner
            box = {"facecolor": style["axes.facecolor"], "edgecolor": "#ffb000"}
            for ax in (ax1, ax2):
                ax.text(0.5, 0.45, NONE_CONVERGED, transform=ax.transAxes, ha="center",
                        va="center", color="#ffb000", fontsize=9, bbox=box)  # fmt: skip

        cap = top
        cx, dx = np.minimum(c_err, cap), np.minimum(d_err, cap)
        ax2.plot([0, cap], [0, cap], color="#5c6670", lw=1.0)
        ax2.axhline(BAND_M, color="#ff4d4f", lw=0.8, ls=":")
        ax2.axvline(BAND_M, color="#ff4d4f", lw=0.8, ls=":")
        capped = ~(np.isfinite(c_err) & np.isfinite(d_err))
        ax2.scatter(dx[~capped], cx[~capped], s=14, color=CANDIDATE_COLOR, alpha=0.85, lw=0)
        if capped.any():
            ax2.scatter(dx[capped], cx[capped], s=22, marker="x", color="#ff4d4f", lw=1.0,
                        label="not converged (at the edge)")  # fmt: skip
            ax2.legend(loc="upper left", frameon=False)
        ax2.set_xlim(0, cap * 1.02)
        ax2.set_ylim(0, cap * 1.02)
        ax2.set_xlabel("defaults [m]\nbelow the diagonal: the session's gains better")
        ax2.set_ylabel("session's gains [m]")
        ax2.set_title(f"Per seed: lower on {better}, higher on {worse} of {n}", loc="left")
        ax2.grid(True, lw=0.5)
        fig.tight_layout(pad=0.4, h_pad=1.0)
        buffer = io.BytesIO()
        fig.savefig(buffer, format="png", dpi=190)
        plt.close(fig)
    return buffer.getvalue()


# ---------------------------------------------------------------------------------------
# The console side: one line of jobs, one worker


@dataclass
class _Cache:
    entries: OrderedDict = field(default_factory=OrderedDict)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def get(self, key: tuple) -> list[Result] | None:
        with self.lock:
            if key in self.entries:
                self.entries.move_to_end(key)
                return self.entries[key]
            return None

    def put(self, key: tuple, results: list[Result]) -> None:
        with self.lock:
            self.entries[key] = results
            self.entries.move_to_end(key)
            while len(self.entries) > CACHE_ENTRIES:
                self.entries.popitem(last=False)


class Evaluator:
    """The console-wide evaluation line and its worker process (started lazily)."""

    def __init__(
        self,
        max_waiting: int = MAX_WAITING,
        nice: int = WORKER_NICE,
        lease_s: float = LEASE_S,
    ) -> None:
        self.max_waiting = max_waiting
        self.nice = nice
        self.lease_s = lease_s
        self.cache = _Cache()
        self._cond = threading.Condition()
        self._waiting: deque[Job] = deque()
        self._running: Job | None = None
        self._pool: ProcessPoolExecutor | None = None
        self._context = forkserver()  # its preload, imported once (not niced)
        self._shared = self._context.Array("d", [0.0, 0.0, -1.0], lock=False)
        self._thread: threading.Thread | None = None
        self._closed = False
        self.workers_started = 0

    # -- any thread ----------------------------------------------------------------------

    def submit(self, request: EvalRequest) -> Job | str:
        """Queue an evaluation: the job, or the reason it was refused (a full line)."""
        with self._cond:
            if self._closed:
                return "the console is stopping"
            self._drop_abandoned()
            if len(self._waiting) >= self.max_waiting:
                busy = 1 if self._running is not None else 0
                return (
                    f"the console's evaluation line is full ({busy} running, "
                    f"{len(self._waiting)} waiting): try again when one finishes"
                )
            job = Job(request, self)
            self._waiting.append(job)
            self._renumber()
            if self._thread is None:
                self._thread = threading.Thread(
                    target=self._loop, name="console-evaluation", daemon=True
                )
                self._thread.start()
                _stop_at_exit(self)
            self._cond.notify_all()
            return job

    def cancel(self, job: Job, reason: str = "cancelled") -> None:
        """Drop a waiting job; ask a running one to stop (its result is discarded)."""
        with self._cond:
            if job.state not in (JobState.QUEUED, JobState.RUNNING):
                return
            job.cancel_reason = job.cancel_reason or reason
            if job in self._waiting:
                self._waiting.remove(job)
                job._update(state=JobState.CANCELLED, error=job.cancel_reason)
                self._renumber()
            elif job is self._running:
                self._shared[2] = float(job.id)
            self._cond.notify_all()

    def worker_pids(self) -> list[int]:
        pool = self._pool
        processes = getattr(pool, "_processes", None) or {}
        return [p.pid for p in list(processes.values()) if p.pid is not None]

    def shutdown(self) -> None:
        """Cancel everything and stop the worker (the console is stopping)."""
        with self._cond:
            self._closed = True
            for job in list(self._waiting):
                job._update(state=JobState.CANCELLED, error="the console stopped")
            self._waiting.clear()
            if self._running is not None:
                self._shared[2] = float(self._running.id)
            self._cond.notify_all()
        self._kill_worker()

    # -- the dispatcher thread -----------------------------------------------------------

    def _drop_abandoned(self) -> None:
        now = time.monotonic()
        for job in [j for j in self._waiting if now - j.seen > self.lease_s]:
            self._waiting.remove(job)
            job._update(state=JobState.CANCELLED, error="the session closed")
        self._renumber()

    def _renumber(self) -> None:
        for place, job in enumerate(self._waiting, start=1):
            if job.status().place != place:
                job._update(place=place)

    def _loop(self) -> None:
        while True:
            with self._cond:
                while not self._closed and not self._waiting:
                    self._cond.wait(1.0)
                    self._drop_abandoned()
                if self._closed:
                    return
                job = self._waiting.popleft()
                self._running = job
                self._shared[2] = -1.0
                self._renumber()
                job._update(state=JobState.RUNNING, place=0, progress=0.0)
            try:
                self._run(job)
            except Exception as error:  # never let the line stop
                job._update(state=JobState.FAILED, error=f"{type(error).__name__}: {error}")
            finally:
                with self._cond:
                    self._running = None

    def _work_for(self, job: Job) -> tuple[_Work, list[tuple[tuple, str]]]:
        """The worker's task, with what the cache already has, and the keys to store."""
        r = job.request
        c_key, d_key = r.key(r.candidate), r.key(r.defaults)
        same = c_key == d_key
        c_cached, d_cached = self.cache.get(c_key), None if same else self.cache.get(d_key)
        store = [] if c_cached is not None else [(c_key, "candidate")]
        if not same and d_cached is None:
            store.append((d_key, "defaults"))
        title = f"{r.scenario}: {len(r.seeds)} seeds × {r.duration:g} s"
        return (
            _Work(
                job.id,
                None if c_cached is not None else r.runs(r.candidate),
                None if same or d_cached is not None else r.runs(r.defaults),
                c_cached,
                d_cached,
                same,
                title,
            ),
            store,
        )

    def _pool_now(self) -> ProcessPoolExecutor:
        if self._pool is None:
            self._pool = ProcessPoolExecutor(
                1, self._context, initializer=_init_worker, initargs=(self._shared, self.nice)
            )
            self.workers_started += 1
        return self._pool

    def _kill_worker(self) -> None:
        pool, self._pool = self._pool, None
        if pool is None:
            return
        processes = list((getattr(pool, "_processes", None) or {}).values())
        for process in processes:
            with contextlib.suppress(Exception):
                process.kill()
        pool.shutdown(wait=False, cancel_futures=True)

    def _run(self, job: Job) -> None:
        task, store = self._work_for(job)
        job._update(runs=len(task.candidate_runs or []) + len(task.defaults_runs or []))
        future = self._pool_now().submit(work, task)
        cancel_seen: float | None = None
        while True:
            try:
                outcome = future.result(timeout=POLL_S)
                break
            except FutureTimeout:
                pass
            except _CancelledError:
                job._update(state=JobState.CANCELLED, error=job.cancel_reason or "cancelled")
                return
            except BrokenProcessPool:
                if cancel_seen is not None or self._closed:  # replaced on purpose
                    job._update(state=JobState.CANCELLED, error=job.cancel_reason)
                else:
                    job._update(state=JobState.FAILED, error=WORKER_DIED)
                self._kill_worker()
                return
            except Exception as error:
                job._update(state=JobState.FAILED, error=f"{type(error).__name__}: {error}")
                return
            now = time.monotonic()
            if int(self._shared[0]) == job.id:
                progress = float(self._shared[1])
                if progress != job.status().progress:
                    job._update(progress=progress)
            if now - job.seen > self.lease_s:
                job.cancel_reason = job.cancel_reason or "the session closed"
                self._shared[2] = float(job.id)
            if int(self._shared[2]) == job.id or self._closed:
                cancel_seen = cancel_seen or now
                if now - cancel_seen > CANCEL_GRACE_S:
                    self._kill_worker()
        if job.cancel_reason or self._closed:
            job._update(state=JobState.CANCELLED, error=job.cancel_reason or "cancelled")
            return
        for key, side in store:
            self.cache.put(key, outcome.candidate if side == "candidate" else outcome.defaults)
        job._update(state=JobState.DONE, outcome=outcome, progress=1.0)


_EVALUATOR: Evaluator | None = None
_EVALUATOR_LOCK = threading.Lock()


def shared_evaluator() -> Evaluator:
    """The console's one evaluator (its worker starts with the first evaluation)."""
    global _EVALUATOR
    with _EVALUATOR_LOCK:
        if _EVALUATOR is None:
            _EVALUATOR = Evaluator()
        return _EVALUATOR


def stop_shared_evaluator() -> None:
    """Stop the console's evaluator and its worker, if one was started. A console worker
    process calls it before it returns: multiprocessing then joins the process's children
    (the evaluation worker would never end) before the exit hooks that stop it run."""
    with _EVALUATOR_LOCK:
        evaluator = _EVALUATOR
    if evaluator is not None:
        evaluator.shutdown()


def _stop_at_exit(evaluator: Evaluator) -> None:
    """Stop the worker before concurrent.futures joins it at interpreter exit (it would
    otherwise wait for a running batch to end)."""
    register: Callable[[Callable[[], None]], None] | None = getattr(
        threading, "_register_atexit", None
    )
    if register is None:
        import atexit

        register = atexit.register
    with contextlib.suppress(RuntimeError):  # already shutting down
        register(evaluator.shutdown)

"""Evaluating gains over many seeds in the console's background process: the same numbers
as the batch engine and the sweep, results shown and marked stale when the gains change,
cancel, one evaluation per session, a bounded line, a worker that dies, a closed session."""

from __future__ import annotations

import math
import os
import signal
import time
from collections.abc import Iterator
from dataclasses import replace

import numpy as np
import pytest
from console_testing import VirtualClock, offline_view, wait_until

from console.evaluation import (
    CANCEL_GRACE_S,
    EvalRequest,
    Evaluator,
    Job,
    JobState,
    JobStatus,
)
from console.tuning import render_outcome
from console.view import SessionView
from sim.batch import batch_metrics
from sim.config import preset
from sim.sweep import evaluate

PAPER = preset("paper").params
SEEDS = (0, 1)
SHORT_S = 40.0  # long enough to converge (about 30 s)


def with_k_p(k_p: float):
    return replace(PAPER, gains=replace(PAPER.gains, k_p=k_p))


def request(k_p: float = 0.35, seeds=SEEDS, duration: float = SHORT_S) -> EvalRequest:
    return EvalRequest(with_k_p(k_p), PAPER, tuple(seeds), duration, "paper")


def finish(job: Job, timeout_s: float = 60.0) -> JobStatus:
    """Wait for a job to end, checking in for it as its session's refresh would."""
    deadline = time.monotonic() + timeout_s
    while job.status().in_flight and time.monotonic() < deadline:
        job.touch()
        time.sleep(0.05)
    return job.status()


@pytest.fixture(scope="module")
def evaluator() -> Iterator[Evaluator]:
    e = Evaluator()
    try:
        yield e
    finally:
        e.shutdown()


@pytest.mark.slow  # about 8 s alone, 30 s on a loaded machine (the worker is niced)
def test_results_are_those_of_the_batch_engine_and_the_sweep(evaluator: Evaluator) -> None:
    job = evaluator.submit(request())
    assert isinstance(job, Job)
    status = finish(job)
    assert status.state is JobState.DONE, status.error
    outcome = status.outcome
    runs = request().runs(with_k_p(0.35)) + request().runs(PAPER)
    # same bits (assert_equal: a NaN figure, e.g. no convergence in 40 s, equals NaN)
    np.testing.assert_equal(outcome.candidate + outcome.defaults, batch_metrics(runs))
    swept = evaluate(request().runs(with_k_p(0.35)), workers=1)
    for ours, theirs in zip(outcome.candidate, swept, strict=True):
        assert ours.keys() == theirs.keys()
        for key, value in ours.items():
            assert value == pytest.approx(theirs[key], rel=1e-6, abs=1e-9, nan_ok=True), key
    assert outcome.candidate_stats["runs"] == len(SEEDS)
    assert outcome.png.startswith(b"\x89PNG") and len(outcome.png) > 20_000
    assert outcome.better + outcome.worse <= len(SEEDS)
    table, _ = render_outcome(request(), outcome, stale=False)
    assert "No seed converged" not in table  # converged in 40 s: compared, no warning

    again = evaluator.submit(request(k_p=0.2))  # the defaults come from the cache
    status = finish(again)
    assert status.state is JobState.DONE
    assert status.outcome.runs_computed == len(SEEDS)
    np.testing.assert_equal(status.outcome.defaults, outcome.defaults)


def test_cancel_a_running_job_and_a_waiting_one() -> None:
    evaluator = Evaluator(max_waiting=1)
    try:
        running = evaluator.submit(request(seeds=range(20), duration=200.0))
        assert wait_until(lambda: running.status().state is JobState.RUNNING)
        waiting = evaluator.submit(request(k_p=0.2))
        refused = evaluator.submit(request(k_p=0.3))
        assert isinstance(refused, str) and "line is full" in refused
        assert waiting.status().state is JobState.QUEUED and waiting.status().place == 1
        waiting.cancel()
        assert waiting.status().state is JobState.CANCELLED  # dropped at once, never run
        assert wait_until(lambda: running.touch() or running.status().progress > 0.01)
        start = time.monotonic()
        running.cancel()
        status = finish(running, timeout_s=CANCEL_GRACE_S + 10)
        assert status.state is JobState.CANCELLED and status.outcome is None
        assert time.monotonic() - start < CANCEL_GRACE_S  # the worker stopped by itself
        assert evaluator.workers_started == 1
    finally:
        evaluator.shutdown()


def test_a_worker_that_dies_fails_its_job_only() -> None:
    evaluator = Evaluator()
    try:
        job = evaluator.submit(request(seeds=range(20), duration=200.0))
        assert wait_until(lambda: job.touch() or job.status().progress > 0.01)
        (pid,) = evaluator.worker_pids()
        assert os.getpriority(os.PRIO_PROCESS, pid) >= os.getpriority(os.PRIO_PROCESS, 0) + 10
        os.kill(pid, signal.SIGKILL)
        status = finish(job)
        assert status.state is JobState.FAILED and "stopped unexpectedly" in status.error
        after = evaluator.submit(request(seeds=(0,), duration=5.0))  # a fresh worker
        assert finish(after).state is JobState.DONE
        assert evaluator.workers_started == 2
    finally:
        evaluator.shutdown()


def test_a_job_whose_session_is_gone_is_dropped() -> None:
    evaluator = Evaluator(lease_s=0.3)
    try:
        job = evaluator.submit(request(seeds=range(10), duration=200.0))
        assert wait_until(lambda: job.status().state is JobState.CANCELLED, timeout_s=10)
        assert "session closed" in job.status().error
    finally:
        evaluator.shutdown()


# -- the Tuning tab -----------------------------------------------------------------------


@pytest.fixture
def view() -> Iterator[SessionView]:
    with offline_view() as v:
        yield v


def run_until(view: SessionView, clock: VirtualClock, done, timeout_s: float = 60.0) -> bool:
    """Tick the view (its refresh polls the job) until `done()`, in wall time."""
    deadline = time.monotonic() + timeout_s
    while not done():
        if time.monotonic() > deadline:
            return False
        clock.run(view, 0.25)
        time.sleep(0.02)
    return True


@pytest.mark.slow  # about 6 s alone, 20 s on a loaded machine
def test_the_tuning_tab_evaluates_shows_and_marks_stale(view: SessionView) -> None:
    clock = VirtualClock()
    panel = view.panel.tuning.evaluation
    assert panel.evaluate_button.label == "Evaluate over 50 seeds"
    assert panel.duration.value == PAPER.duration  # the scenario's, by default
    panel.seeds.value, panel.duration.value = 3, 1e6  # clamped: 5 seeds, 200 s at most
    clock.run(view, 0.3)
    assert panel.evaluate_button.label == "Evaluate over 5 seeds"
    assert (panel.seeds.value, panel.duration.value) == (5, 200)  # shown as used, and told:
    assert "Duration [s]: 1e+06 is outside 10 to 200; 200 is used." in panel.status.content
    panel.duration.value = 20.0  # quick: the runs have not converged yet
    view.panel.param_handles["gains.k_p"].value = 0.35
    view.panel.param_handles["gains.k_omega"].value = 1.5
    clock.run(view, 0.3)
    panel.evaluate_button.value = True  # a click
    panel.evaluate_button.value = True  # a second one while it runs: ignored, and said so
    assert "already" in panel.notice
    job = panel.job
    assert job.request.seeds == tuple(range(5)) and job.request.duration == 20.0
    assert job.request.defaults.gains == PAPER.gains and job.request.candidate.gains.k_p == 0.35
    assert run_until(view, clock, lambda: job.status().state is JobState.DONE)
    clock.run(view, 0.3)
    table, figure = panel.table.content, panel.figure.content
    for text in ("session", "defaults", "median", "Within r_safe ± 0.5 m", "k_p 0.35 (0.25)",
                 "k_ω 1.5 (1)"):  # each gain named as its slider  # fmt: skip
        assert text in table, text
    # 20 s is too short to converge: said as such, not as "never"
    assert "Not converged in 20 s" in table and "&gt; 20" in table and "never" not in table
    assert "No seed converged in 20 s</b> on either side" in table
    assert "data:image/png;base64," in figure
    assert "Done" in panel.status.content and not panel.progress.visible
    assert "ignored" not in panel.status.content  # the notice went with the job
    assert panel.stale.content == ""

    view.panel.param_handles["gains.k_p"].value = 0.4  # the result goes stale, and stays
    clock.run(view, 0.3)
    assert "Stale" in panel.stale.content and "gains.k_p" in panel.stale.content
    assert "opacity" in panel.table.content and "data:image/png" in panel.figure.content
    view.panel.param_handles["gains.k_p"].value = 0.35  # back: current again
    clock.run(view, 0.3)
    assert panel.stale.content == "" and "opacity" not in panel.table.content


def test_a_gain_change_cancels_an_evaluation_in_flight(view: SessionView) -> None:
    clock = VirtualClock()
    panel = view.panel.tuning.evaluation
    panel.seeds.value = 20
    panel.evaluate_button.value = True
    clock.run(view, 0.3)
    assert panel.progress.visible and panel.cancel_button.visible
    view.panel.param_handles["gains.k_omega"].value = 2.0
    assert run_until(view, clock, lambda: not panel.job.status().in_flight, timeout_s=15)
    status = panel.job.status()
    assert status.state is JobState.CANCELLED and "gains.k_omega" in status.error
    clock.run(view, 0.3)
    assert "stopped" in panel.status.content and not panel.cancel_button.visible
    assert math.isclose(view.session.params.gains.k_omega, 2.0)

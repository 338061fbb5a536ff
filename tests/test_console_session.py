"""The session loop: commands at step boundaries, real-time pacing, pause/step/reset,
fault containment, snapshots."""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import pytest

import console.session as session_module
from console.alarms import Alarm
from console.scheduler import Scheduler
from console.session import (
    MAX_CATCHUP_WALL_S,
    ChangeParams,
    Pause,
    Reset,
    Resume,
    Session,
    SetSpeed,
    Snapshot,
    StepOnce,
)
from sim import commands as cmd
from sim.config import preset
from sim.log import COLUMNS, POSITION_MODES
from sim.params import HeadingMode, PositionMode

STAY = cmd.Gesture.STAY


@pytest.fixture
def session() -> Session:
    return Session(preset("paper"))


def run(session: Session, seconds: float) -> int:
    """Advance in 10 ms ticks, as the scheduler does; return the steps run."""
    return sum(session.advance(0.01) for _ in range(round(seconds / 0.01)))


def test_commands_wait_for_the_next_step_boundary(session: Session) -> None:
    run(session, 0.5)
    k = session.state.k
    session.submit(cmd.DiverGesture(cmd.Gesture.STAY))
    session.submit(cmd.DiverGesture(cmd.Gesture.LOOK_AT_ME))
    assert session.state.guidance.position_mode is PositionMode.FOLLOW  # only queued
    assert session.advance(0.0) == 0  # no wall time: no step, but the boundary applies them
    assert session.state.k == k
    assert session.state.guidance.position_mode is PositionMode.HOLD
    assert session.state.guidance.heading_mode is HeadingMode.FACE_DIVER
    retasks = [e for e in session.events if e.kind == "retask"]
    assert [e.t for e in retasks] == [session.state.t] * 2
    assert "gesture ‘stay’: R2 · stay here" in retasks[0].text


def test_changes_of_one_control_merge_only_within_a_second(session: Session) -> None:
    """A drag (changes 0.1 s apart) is one event; a speed held for 2 s stays in the log,
    and one speed press among other events is its own event (the review saw x5 and x10
    vanish behind a later x1)."""
    for factor in (2.0, 5.0, 10.0):
        session.submit(SetSpeed(factor))
        run(session, 0.1)
    run(session, 2.0)
    session.submit(SetSpeed(1.0))
    run(session, 0.1)
    assert [e.text for e in session.events if e.key == "speed"] == ["speed ×10", "speed ×1"]


def test_commands_from_other_threads_apply_between_steps(session: Session) -> None:
    """A thread hammering gestures while the loop steps: every step sees one mode."""
    gestures = [cmd.Gesture.STAY, cmd.Gesture.FOLLOW_ME]
    stop = threading.Event()

    def hammer() -> None:
        i = 0
        while not stop.is_set():
            session.submit(cmd.DiverGesture(gestures[i % 2]))
            i += 1

    thread = threading.Thread(target=hammer)
    thread.start()
    try:
        for _ in range(200):
            session.advance(0.01)
    finally:
        stop.set()
        thread.join()
    session.advance(0.0)
    assert session.state.k == 200
    assert session.fault is None
    assert session.log.n == 20
    for gesture, mode in ((cmd.Gesture.FOLLOW_ME, PositionMode.FOLLOW), (STAY, PositionMode.HOLD)):
        session.submit(cmd.DiverGesture(gesture))
        assert run(session, 0.1) == 10  # one more log row
        assert session.log.column("position_mode")[-1] == POSITION_MODES.index(mode)


def test_advance_pays_wall_time_with_whole_steps(session: Session) -> None:
    for _ in range(300):
        session.advance(0.013)  # not a multiple of dt: the remainder carries over
    assert session.state.k == pytest.approx(300 * 1.3, abs=1)


def test_catch_up_is_capped_so_a_stall_lowers_the_rtf(session: Session) -> None:
    cap = round(MAX_CATCHUP_WALL_S / session.params.dt)
    assert session.advance(2.0) == cap  # a 2 s stall does not run 200 steps at once
    assert session.advance(0.0) <= cap  # at most one cap of debt is kept
    assert session.advance(0.0) == 0
    assert session.state.t < 0.2


def test_speed_is_clamped(session: Session) -> None:
    session.submit(SetSpeed(1e6))
    session.advance(0.0)
    assert session.speed == 10.0
    session.submit(SetSpeed(-3))
    session.advance(0.0)
    assert session.speed == 0.25


def test_pause_step_resume(session: Session) -> None:
    run(session, 0.2)
    session.submit(Pause())
    assert run(session, 1.0) == 0
    k = session.state.k
    session.submit(StepOnce())
    session.advance(0.0)
    assert session.state.k == k + 1
    assert run(session, 0.5) == 0
    session.submit(Resume())
    assert session.advance(0.04) == 4


def test_reset_restarts_with_current_params_or_a_scenario(session: Session) -> None:
    session.submit(ChangeParams({"gains.k_p": 0.9}))
    run(session, 1.0)
    generation = session.generation
    session.submit(Reset())
    session.advance(0.0)
    assert (session.state.k, session.log.n, session.generation) == (0, 0, generation + 1)
    assert session.params.gains.k_p == 0.9
    session.submit(Reset(preset("strong_current")))
    session.advance(0.0)
    assert session.params.current.v_n == (0.0, 0.35, 0.0)
    assert session.params.gains.k_p == preset("paper").params.gains.k_p


def test_invalid_param_changes_are_rejected_and_logged(session: Session) -> None:
    before = session.params
    session.submit(ChangeParams({"gains.k_p": -4.0}))
    session.submit(ChangeParams({"gains.no_such_gain": 1.0}))
    session.advance(0.0)
    assert session.params is before
    errors = [e.text for e in session.events if e.kind == "error"]
    assert len(errors) == 2 and "gains.k_p" in errors[0]


def test_param_changes_reach_the_next_step(session: Session) -> None:
    session.submit(ChangeParams({"current.v_n": (0.0, 0.5, 0.0)}))
    session.advance(0.02)
    assert session.outputs is not None
    np.testing.assert_allclose(session.outputs.current, (0.0, 0.5, 0.0))


def test_a_numerical_fault_stops_only_this_session_and_reset_recovers(session: Session) -> None:
    run(session, 0.5)
    x = session.state.x.copy()
    x[7:13] = 1e6  # the vehicle "explodes": the next integration is not finite
    session.state = session.state._replace(x=x)
    run(session, 0.1)
    assert session.fault is not None and "numerical fault" in session.fault
    assert Alarm.FAULT in session.alarms.active
    k = session.state.k
    assert run(session, 1.0) == 0 and session.state.k == k  # stopped, not spinning
    assert any(e.kind == "error" for e in session.events)
    session.submit(Reset(preset("paper")))
    run(session, 0.1)
    assert session.fault is None and session.state.k == 10
    assert Alarm.FAULT not in session.alarms.active


def test_an_exception_in_step_is_a_fault_not_a_crash(
    session: Session, monkeypatch: pytest.MonkeyPatch
) -> None:
    def broken_step(*args: object) -> None:
        raise FloatingPointError("injected")

    monkeypatch.setattr(session_module, "step", broken_step)
    assert run(session, 0.1) == 0
    assert session.fault is not None and "injected" in session.fault
    monkeypatch.undo()
    session.submit(Reset())
    assert run(session, 0.1) == 10


def test_snapshot_is_a_copy_with_the_run_csv_columns(session: Session) -> None:
    run(session, 1.0)
    request = Snapshot()
    session.submit(request)
    session.advance(0.0)
    snapshot = request.reply.result(timeout=1.0)
    rows = snapshot.log.n
    assert rows == 10  # one row per log_every = 10 steps
    run(session, 1.0)
    assert snapshot.log.n == rows and session.log.n == 2 * rows
    header = snapshot.log.csv_text().splitlines()[0]
    assert [h.split(" [")[0] for h in header.split(",")] == list(COLUMNS)


@pytest.mark.solo  # the wall clock
def test_real_time_pacing_holds_the_requested_speed() -> None:
    """Over several seconds of wall clock the sim advances speed x wall time, within 5 %."""
    for speed in (1.0, 4.0):
        session = Session(preset("paper"))
        session.submit(SetSpeed(speed))
        scheduler = Scheduler()
        scheduler.add(_Advancer(session))
        scheduler.start()
        try:
            time.sleep(0.5)  # warm up
            wall0, sim0 = time.monotonic(), session.state.t
            time.sleep(3.0)
            wall1, sim1 = time.monotonic(), session.state.t
        finally:
            scheduler.stop()
        ratio = (sim1 - sim0) / (wall1 - wall0) / speed
        assert ratio == pytest.approx(1.0, abs=0.05), f"speed x{speed}: ratio {ratio:.3f}"
        assert session.rtf / speed == pytest.approx(1.0, abs=0.1)  # the displayed 2 s figure


class _Advancer:
    def __init__(self, session: Session) -> None:
        self.session = session

    def tick(self, now: float, wall_dt: float) -> None:
        self.session.advance(wall_dt)


def test_a_failing_command_is_logged_and_the_rest_of_the_batch_applies(
    session: Session, monkeypatch: pytest.MonkeyPatch
) -> None:
    def broken(*args: object) -> None:
        raise RuntimeError("injected")

    monkeypatch.setattr(session_module, "apply_command", broken)
    session.submit(cmd.DiverGesture(cmd.Gesture.STAY))
    session.submit(SetSpeed(2.0))
    session.advance(0.0)
    assert session.speed == 2.0
    assert any("DiverGesture failed" in e.text for e in session.events if e.kind == "error")


def test_a_flood_of_commands_is_bounded_and_consecutive_resets_coalesce(
    session: Session,
) -> None:
    run(session, 0.2)
    generation = session.generation
    for _ in range(session_module.MAX_PENDING + 10):
        session.submit(Reset())
    session.advance(0.0)
    assert session.generation == generation + 1  # one reset, not 256
    assert any("10 commands dropped" in e.text for e in session.events if e.kind == "error")
    request = Snapshot()
    session.submit(request)  # the queue has room again
    session.advance(0.0)
    assert request.reply.result(timeout=1.0).log.n == 0


def test_coalesced_resets_keep_the_scenario_asked_for(session: Session) -> None:
    session.submit(Reset(preset("strong_current")))
    session.submit(Reset())  # "restart with the current settings": those of strong_current
    session.advance(0.0)
    assert session.scenario.name == "strong_current"
    assert session.params.current.v_n == (0.0, 0.35, 0.0)


def test_an_event_shows_the_numbers_an_operator_gave_not_float_noise(session: Session) -> None:
    """A swim straight east from the sliders is (0.5 cos 90°, 0.5 sin 90°, 0): its event
    read "(3.06e-17, 0.5, 0) m/s"."""
    east = (0.5 * math.cos(math.pi / 2), 0.5, -0.0)
    kind, text, _ = session_module.describe(cmd.SetDiverVelocity(east), session.state)
    assert (kind, text) == ("change", "diver swims at (0, 0.5, 0) m/s")
    _, moved, _ = session_module.describe(cmd.MoveDiver((12.25, -3.0, 8.0)), session.state)
    assert moved == "diver moved to (12.2, -3, 8) m"

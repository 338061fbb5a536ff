"""A console session: one simulation paced to the wall clock and driven by queued commands.

The session is the one mutable owner of a simulation: its params, `SimState`, `Log`,
event log and alarms. Browser callbacks never touch it: they `submit` typed commands (the
sim's own `sim.commands` or the session's `Pause`, `Resume`, `StepOnce`, `Reset`,
`SetSpeed`, `ChangeParams`, `Snapshot`) and `advance` applies them between two steps.

`advance(wall_dt)` owes the simulation `wall_dt * speed` seconds and runs the whole steps
that pay for it, so the sim clock follows the wall clock without drift. One call does at
most `MAX_CATCHUP_WALL_S` of wall time worth of steps and drops any older debt: a machine
that cannot keep up runs at a lower real-time factor instead of spiralling.

A numerical fault (`state.fault`, or an exception in `step`) stops this session with a
message until `Reset`; it never leaves the session.
"""

from __future__ import annotations

import logging
import math
import queue
import threading
from collections import deque
from concurrent.futures import Future
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from console.alarms import AlarmChange, AlarmMonitor, active_conditions
from console.tuning import GESTURE_NAMES, HEADING_NAMES, POSITION_NAMES, change_text
from sim import commands as cmd
from sim.config import ConfigError, Scenario, with_changes
from sim.log import Log
from sim.loop import Outputs, SimState, apply_command, init_state, step
from sim.params import DiverMotion, SimParams

SPEED_MIN, SPEED_MAX = 0.25, 10.0
MAX_CATCHUP_WALL_S = 0.05  # wall time worth of steps one `advance` may run
RTF_WINDOW_S = 2.0  # wall time over which the real-time factor is measured
LOG_MAX_ROWS = 36_000  # a console log keeps the latest rows (1 h at 10 Hz, about 23 MB)
EVENTS_KEPT = 500
MERGE_WITHIN_S = 1.0  # wall s: changes of one control this close are one event (a drag)
MAX_PENDING = 256  # queued commands kept; a flood beyond this is dropped and logged
FIXES_KEPT = 16  # latest USBL fixes kept for the scene
FIX_HISTORY_KEPT = 4096  # USBL fixes kept for recordings: an hour at 1 Hz, as the log
PARAMS_KEPT = 1000  # the settings after each change, for a replay of the moment before it


@dataclass(frozen=True)
class Pause:
    pass


@dataclass(frozen=True)
class Resume:
    pass


@dataclass(frozen=True)
class StepOnce:
    """One sim step while paused."""


@dataclass(frozen=True)
class Reset:
    """Start again at t = 0 with the current params, or with those of `scenario`."""

    scenario: Scenario | None = None


@dataclass(frozen=True)
class SetSpeed:
    factor: float  # clamped to [SPEED_MIN, SPEED_MAX]


@dataclass(frozen=True)
class ChangeParams:
    """Dotted-path parameter changes, validated by `sim.config.with_changes`."""

    changes: dict[str, Any]


@dataclass(frozen=True)
class SessionSnapshot:
    log: Log  # a copy, safe to read from any thread
    params: SimParams
    events: tuple[Event, ...]
    scenario_name: str
    fixes: tuple[tuple[float, np.ndarray], ...] = ()  # (t, USBL fix in {N})
    param_changes: tuple[tuple[float, SimParams], ...] = ()  # (t, params for rows after t)


@dataclass(frozen=True)
class Snapshot:
    """Ask for a copy of the log, params and events (for downloads)."""

    reply: Future[SessionSnapshot] = field(default_factory=Future)


ControlCommand = Pause | Resume | StepOnce | Reset | SetSpeed | ChangeParams | Snapshot
SessionCommand = ControlCommand | cmd.Command
SIM_COMMANDS = (
    cmd.SetPositionMode,
    cmd.SetHeadingMode,
    cmd.DiverGesture,
    cmd.MoveDiver,
    cmd.SetDiverVelocity,
)


@dataclass(frozen=True)
class Event:
    """One line of the session's event log."""

    t: float  # sim time, s
    kind: str  # retask, change, alarm, clear, session, error
    text: str
    key: str = ""  # consecutive events with the same key replace each other


LOGGER = logging.getLogger(__name__)


class Session:
    def __init__(self, scenario: Scenario) -> None:
        self.speed = 1.0
        self.paused = False
        self.n_events = 0  # events ever logged (the deque keeps the latest)
        self.events_not_kept = 0  # this run's events pushed out of the deque
        self.n_applied = 0  # commands applied so far
        self.events: deque[Event] = deque(maxlen=EVENTS_KEPT)
        self._queue: queue.Queue[SessionCommand] = queue.Queue(MAX_PENDING)
        self._dropped = 0  # commands refused since the last boundary (guarded by _drop_lock)
        self._drop_lock = threading.Lock()
        self._wall = 0.0  # wall time seen by `advance`, s
        self._keyed_wall = -math.inf  # wall time of the last event with a key
        self._rtf_samples: deque[tuple[float, float]] = deque()
        self.generation = 0
        self._start(scenario)

    # -- called from any thread ---------------------------------------------------------

    def submit(self, command: SessionCommand) -> None:
        """Queue a command for the next step boundary (thread-safe); drop it when
        MAX_PENDING commands already wait."""
        try:
            self._queue.put_nowait(command)
        except queue.Full:
            if isinstance(command, Snapshot):
                command.reply.cancel()
            with self._drop_lock:
                self._dropped += 1

    # -- called from the loop thread only -----------------------------------------------

    @property
    def running(self) -> bool:
        return not self.paused and self.fault is None

    @property
    def rtf(self) -> float:
        """Measured real-time factor (sim s per wall s) over the last RTF_WINDOW_S."""
        if len(self._rtf_samples) < 2:
            return math.nan
        (w0, t0), (w1, t1) = self._rtf_samples[0], self._rtf_samples[-1]
        return (t1 - t0) / (w1 - w0) if w1 - w0 > 0.2 else math.nan

    def advance(self, wall_dt: float) -> int:
        """Apply queued commands, then run the steps owed for `wall_dt` s of wall time.
        Returns the number of steps run."""
        self._apply_pending()
        self._wall += wall_dt
        steps = 0
        if self.running:
            dt = self.params.dt
            cap = math.ceil(MAX_CATCHUP_WALL_S * self.speed / dt)
            self._owed += wall_dt * self.speed
            steps = min(int(self._owed / dt + 1e-6), cap)
            self._owed = min(self._owed - steps * dt, cap * dt)
            steps = self._run(steps)
            self._sample_rtf()
        self._update_alarms()
        return steps

    def _start(self, scenario: Scenario) -> None:
        self.scenario = scenario
        self.params = scenario.params
        self.state: SimState = init_state(self.params)
        self.outputs: Outputs | None = self._preview()
        self.fixes: deque[tuple[float, np.ndarray]] = deque(maxlen=FIXES_KEPT)
        self.fix_history: deque[tuple[float, np.ndarray]] = deque(maxlen=FIX_HISTORY_KEPT)
        # (t, params) from t on (rows logged after t): the run's start, then each change
        self.param_history: deque[tuple[float, SimParams]] = deque(
            [(self.state.t, self.params)], maxlen=PARAMS_KEPT
        )
        self.log = Log.with_capacity(4096, LOG_MAX_ROWS)
        self.fault: str | None = None
        self.alarms = AlarmMonitor()
        self._owed = 0.0
        self._rtf_samples.clear()
        self.generation += 1

    def _preview(self) -> Outputs | None:
        """What the current state shows, so that a paused restart, drag or change is drawn at
        once. The step is pure and its result is not kept: the run is unchanged."""
        try:
            with np.errstate(all="ignore"):
                _, outputs = step(self.state, None, self.params)
        except Exception:  # the first real step reports the fault
            return None
        return outputs

    def _run(self, n: int) -> int:
        with np.errstate(all="ignore"):  # a fault is found by fault_of, not by a warning
            for k in range(n):
                if not self._step():
                    return k
        return n

    def _step(self) -> bool:
        """One sim step (inside np.errstate(all="ignore")); False once a fault stopped the
        session."""
        k = self.state.k
        try:
            state, outputs = step(self.state, None, self.params)
        except Exception as error:  # a failing step stops this session, never the server
            self._stop_on_fault(f"{type(error).__name__} in step: {error}")
            return False
        self.state, self.outputs = state, outputs
        if k % self.params.log_every == 0:
            self.log.record(outputs)
        if outputs.new_fix is not None:
            self.fixes.append((outputs.t, outputs.new_fix))
            self.fix_history.append((outputs.t, outputs.new_fix))
        if state.fault is not None:
            self._stop_on_fault(state.fault)
            return False
        return True

    def _stop_on_fault(self, message: str) -> None:
        self.fault = message
        self._log("error", f"simulation stopped: {message}. Reset to start again.")

    def _sample_rtf(self) -> None:
        self._rtf_samples.append((self._wall, self.state.t))
        while self._wall - self._rtf_samples[0][0] > RTF_WINDOW_S:
            self._rtf_samples.popleft()

    def _update_alarms(self) -> None:
        conditions = active_conditions(self.outputs, self.params, self.fault)
        for change in self.alarms.update(self.state.t, conditions):
            self._log_alarm(change)

    def _log_alarm(self, change: AlarmChange) -> None:
        if change.raised:
            self._log("alarm", f"ALARM {change.alarm.value}: {change.detail}")
        else:
            self._log("clear", f"cleared: {change.alarm.value}")

    def _log(self, kind: str, text: str, key: str = "") -> None:
        """Log an event; one with the key of the last event, within MERGE_WITHIN_S of it,
        replaces it: a slider drag is one change, a speed held for a while is kept."""
        event = Event(self.state.t, kind, text, key)
        merge = self._wall - self._keyed_wall < MERGE_WITHIN_S
        if key:
            self._keyed_wall = self._wall
        if key and merge and self.events and self.events[-1].key == key:
            self.events[-1] = event
            return
        self.events_not_kept += len(self.events) == self.events.maxlen
        self.events.append(event)
        self.n_events += 1

    def _apply_pending(self) -> None:
        """Apply what was queued before this boundary; of consecutive resets only the last."""
        if self._queue.empty() and not self._dropped:  # most ticks: nothing to do
            return
        batch: list[SessionCommand] = []
        for _ in range(self._queue.qsize()):
            command = self._queue.get_nowait()
            if isinstance(command, Reset) and batch and isinstance(batch[-1], Reset):
                command = Reset(command.scenario or batch.pop().scenario)
            batch.append(command)
        for command in batch:
            self._apply_safely(command)
            self.n_applied += 1
        self._log_dropped()  # after the batch, so that a reset in it keeps this message
        # A drag or change while paused is drawn at once. Not after Step, whose outputs are
        # real, nor after Reset, which previews t = 0 itself.
        redraw = any(isinstance(c, (*SIM_COMMANDS, ChangeParams)) for c in batch)
        if redraw and self.paused and self.fault is None:
            self.outputs = self._preview() or self.outputs

    def _log_dropped(self) -> None:
        with self._drop_lock:
            dropped, self._dropped = self._dropped, 0
        if dropped:
            self._log("error", f"{dropped} commands dropped: more than {MAX_PENDING} waiting")

    def _apply_safely(self, command: SessionCommand) -> None:
        """Apply one command; one that fails is logged and skipped, not the whole batch."""
        try:
            self._apply(command)
        except Exception as error:
            LOGGER.exception("command %r failed", command)
            if isinstance(command, Snapshot):
                command.reply.set_exception(error)
            self._log("error", f"{type(command).__name__} failed: {type(error).__name__}")

    def _apply(self, command: SessionCommand) -> None:
        if isinstance(command, SIM_COMMANDS):
            self._apply_sim_command(command)
        elif isinstance(command, ChangeParams):
            self._change_params(command.changes)
        elif isinstance(command, Snapshot):
            command.reply.set_result(self._snapshot())
        else:
            self._apply_control(command)

    def _apply_control(self, command: ControlCommand) -> None:
        if isinstance(command, Pause | Resume):
            self.paused = isinstance(command, Pause)
            self._owed = 0.0
            self._rtf_samples.clear()
            self._log("session", "paused" if self.paused else "running", key="run")
        elif isinstance(command, StepOnce):
            if self.paused and self.fault is None:
                self._run(1)
        elif isinstance(command, SetSpeed):
            self.speed = min(max(float(command.factor), SPEED_MIN), SPEED_MAX)
            self._rtf_samples.clear()
            self._log("session", f"speed ×{self.speed:g}", key="speed")
        elif isinstance(command, Reset):
            self._start(command.scenario or replace(self.scenario, params=self.params))
            self.events.clear()  # the event log, like the data log, covers this run only
            self.events_not_kept = 0
            self._log("session", f"reset: scenario {self.scenario.name}")

    def _apply_sim_command(self, command: cmd.Command) -> None:
        scripted_or_wandering = self.params.diver.motion is not DiverMotion.CONSTANT
        if isinstance(command, cmd.SetDiverVelocity) and scripted_or_wandering:
            self._change_params({"diver.motion": "constant"})  # the operator takes over
        self.state = apply_command(self.state, command, self.params)
        self._log(*describe(command, self.state))

    def _change_params(self, changes: dict[str, Any]) -> None:
        try:
            params = with_changes(self.params, changes)
        except ConfigError as error:
            self._log("error", "rejected: " + "; ".join(error.problems))
            return
        if params == self.params:
            return
        self.params = params
        if self.param_history[-1][0] == self.state.t:  # a drag while paused: one entry
            self.param_history[-1] = (self.state.t, params)
        else:
            self.param_history.append((self.state.t, params))
        text = ", ".join(change_text(path, value) for path, value in changes.items())
        self._log("change", text, key="change:" + ",".join(changes))

    def _snapshot(self) -> SessionSnapshot:
        log = Log(self.log.rows().copy(), self.log.max_rows, self.log.n)
        return SessionSnapshot(
            log, self.params, tuple(self.events), self.scenario.name, tuple(self.fix_history),
            tuple(self.param_history),
        )  # fmt: skip


def describe(command: cmd.Command, state: SimState) -> tuple[str, str, str]:
    """(kind, text, key) of the event that logs an applied sim command."""
    g = state.guidance
    modes = f"{POSITION_NAMES[g.position_mode]}, {HEADING_NAMES[g.heading_mode]}"
    if isinstance(command, cmd.DiverGesture):
        return "retask", f"gesture ‘{GESTURE_NAMES[command.gesture]}’: {modes}", ""
    if isinstance(command, cmd.SetPositionMode | cmd.SetHeadingMode):
        return "retask", f"operator: {modes}", ""
    if isinstance(command, cmd.MoveDiver):
        return "change", f"diver moved to {_shown(command.p_n)} m", "diver"
    assert isinstance(command, cmd.SetDiverVelocity)
    return "change", f"diver swims at {_shown(command.v_n)} m/s", "diver_v"


def _shown(value: Any) -> str:
    if isinstance(value, float):  # to the micrometre: a speed of 3e-17 m/s from cos(90°) is 0
        return f"{round(value, 6) + 0.0:.3g}"
    if isinstance(value, tuple | list):
        return "(" + ", ".join(_shown(v) for v in value) + ")"
    return str(getattr(value, "value", value))

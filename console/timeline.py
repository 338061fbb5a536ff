"""The console's timeline: a run's history (log rows, fixes, events) scrubbed, played and
stepped, and the moment chosen drawn by the live view's own scene, plots and status.

`History` is a read-only view of a run: the live session's (its log, fix history and event
log, shared, not copied: the view reads them on the loop thread that writes them) or an
opened recording's (`sim.playback`). `Replay` is the timeline's state: the moment shown,
playing or not and at what rate, and whether the replay paused the live simulation (which
"back to live" then resumes). Lookups are binary searches: a scrub over an hour of history
costs the same as over a minute (bench/bench_replay.py).
"""

from __future__ import annotations

import bisect
import math
import queue
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import Protocol

import numpy as np

from console.replay import LoggedMoment, fixes_until, log_until
from console.session import Pause, Resume, Session
from sim.log import INDEX, Log
from sim.params import SimParams
from sim.recording import ParamChanges

RATES = (0.5, 1.0, 2.0, 5.0, 10.0)  # playback rates offered, sim s per wall s
EVENT_KINDS = frozenset({"mode", "retask", "alarm"})  # what "previous/next event" jumps to
EPS_S = 1e-6


class TimedEvent(Protocol):
    t: float
    kind: str
    text: str


@dataclass(frozen=True)
class History:
    """A run to scrub: its log rows (t ascending), USBL fixes, events and params. The fixes
    and events are read (copied into lists) only when first asked for: a live history is
    made again every tick while the simulation runs on, and drawn far less often."""

    log: Log
    params: SimParams
    source_fixes: Sequence[tuple[float, np.ndarray]]
    source_events: Sequence[TimedEvent]
    name: str  # "this session" or the recording's file name
    param_changes: Sequence[tuple[float, SimParams]] = ()  # (t, params for rows after t)

    @cached_property
    def _settings(self) -> ParamChanges:
        return ParamChanges.of(self.params, self.param_changes)

    def params_at(self, t: float) -> SimParams:
        """The settings a row logged at `t` was run with (the earliest kept before them)."""
        return self._settings.at(t)

    @cached_property
    def fixes(self) -> list[tuple[float, np.ndarray]]:
        return list(self.source_fixes)

    @cached_property
    def fix_times(self) -> list[float]:
        return [t for t, _ in self.fixes]

    @cached_property
    def events(self) -> list[TimedEvent]:
        return list(self.source_events)

    @cached_property
    def event_times(self) -> list[float]:
        """Times of the events "previous/next event" stops at."""
        return [e.t for e in self.events if e.kind in EVENT_KINDS]

    @property
    def empty(self) -> bool:
        return self.log.n == 0

    @property
    def times(self) -> np.ndarray:
        return self.log.data[: self.log.n, INDEX["t"]]

    @property
    def span(self) -> tuple[float, float]:
        """(first, last) logged time; (0, 0) before the first row."""
        t = self.times
        return (float(t[0]), float(t[-1])) if len(t) else (0.0, 0.0)

    def row_at(self, t: float) -> int:
        """The last row logged at or before `t` (the first row for a t before it)."""
        return max(int(np.searchsorted(self.times, t + EPS_S, side="right")) - 1, 0)

    def event_before(self, t: float) -> float | None:
        """The time of the latest mode change, gesture or alarm strictly before `t`."""
        i = bisect.bisect_left(self.event_times, t - EPS_S)
        return self.event_times[i - 1] if i > 0 else None

    def event_after(self, t: float) -> float | None:
        """The time of the earliest mode change, gesture or alarm strictly after `t`."""
        i = bisect.bisect_right(self.event_times, t + EPS_S)
        return self.event_times[i] if i < len(self.event_times) else None

    def events_until(self, t: float) -> list[TimedEvent]:
        return [e for e in self.events if e.t <= t + EPS_S]

    def moment(self, i: int) -> LoggedMoment:
        row = self.log.data[i]
        return LoggedMoment(row, self.params_at(float(row[INDEX["t"]])))

    def log_until(self, i: int) -> Log:
        return log_until(self.log, i)

    def fixes_until(self, t: float) -> Sequence[tuple[float, np.ndarray]]:
        return fixes_until(self.fixes, self.fix_times, t)


@dataclass
class Replay:
    """The timeline's state. `t` is the moment shown; `live` whether `history` is the live
    session's (its end moves on while the simulation keeps running)."""

    history: History
    t: float
    live: bool
    paused_live: bool  # the replay paused the live simulation: back to live resumes it
    playing: bool = False
    rate: float = 1.0

    def seek(self, t: float) -> None:
        if not math.isfinite(t):
            return  # a slider read mid-resend (console.tabs.replay_tab) is no moment
        first, last = self.history.span
        self.t = min(max(float(t), first), last)

    def play(self, wall_dt: float) -> None:
        """Move on `wall_dt * rate` while playing; stop at the end."""
        if not self.playing:
            return
        self.seek(self.t + wall_dt * self.rate)
        if self.t >= self.history.span[1]:
            self.playing = False

    def step(self, rows: int) -> None:
        """Move one log row back (-1) or on (+1)."""
        if self.history.empty:
            return
        i = min(max(self.history.row_at(self.t) + rows, 0), self.history.log.n - 1)
        self.t = float(self.history.times[i])

    def jump(self, direction: int) -> bool:
        """Go to the previous (-1) or next (+1) event; False if there is none."""
        h = self.history
        target = h.event_before(self.t) if direction < 0 else h.event_after(self.t)
        if target is not None:
            self.seek(target)
        return target is not None


class Timeline:
    """One view's timeline: the replay (None: the live view) and the operator's requests.

    Callbacks (any thread) `request` an action; `apply` runs them on the loop thread,
    before the session advances, so a pause the replay asks for holds from that tick."""

    def __init__(self, session: Session) -> None:
        self.session = session
        self.replay: Replay | None = None
        self.keep_running = False  # replaying leaves the live simulation running
        self.rate = 1.0
        self.note = ""  # what the operator's last move could not do, shown by the Replay tab
        self._intended: bool | None = None  # the live run state this tick's requests left
        self._requests: queue.SimpleQueue[Callable[[Timeline], None]] = queue.SimpleQueue()

    def request(self, action: Callable[[Timeline], None]) -> None:
        self._requests.put(action)

    def apply(self, wall_dt: float) -> bool:
        """Run the requests, follow the live history, play on; True if the operator
        changed something (then everything is drawn at once)."""
        changed = False
        if not self._requests.empty():
            self.note = ""  # a new move: the last one's note goes
        while not self._requests.empty():
            self._requests.get()(self)
            changed = True
        self._intended = None  # the session applies the Pause/Resume submitted before it steps
        replay = self.replay
        if replay is not None:
            if replay.live:  # the session may run on, restart, or log an event
                replay.history = self.live_history()
                replay.seek(replay.t)
            replay.play(wall_dt)
        return changed

    def live_history(self) -> History:
        s = self.session
        return History(s.log, s.params, s.fix_history, s.events, "this session", s.param_history)

    def _live_running(self) -> bool:
        """Whether the live simulation runs once what this tick submitted is applied (the
        session applies a Pause or Resume only when it next advances)."""
        return self.session.running if self._intended is None else self._intended

    def _set_live_running(self, running: bool) -> None:
        if running != self._live_running():
            self.session.submit(Resume() if running else Pause())
        self._intended = running

    # -- actions (loop thread) ---------------------------------------------------------

    def replay_session(self) -> Replay:
        """The replay of this session, entered at its latest moment if not yet in it."""
        if self.replay is None or not self.replay.live:
            self.open(self.live_history(), live=True)
        assert self.replay is not None
        return self.replay

    def open(self, history: History, live: bool = False) -> None:
        """Replay `history` from its start (the session's from its end), pausing the live
        simulation unless the operator keeps it running."""
        paused_live = self.replay.paused_live if self.replay else False
        if not self.keep_running and self._live_running():
            self._set_live_running(False)
            paused_live = True
        first, last = history.span
        self.replay = Replay(history, last if live else first, live, paused_live, rate=self.rate)

    def scrub(self, t: float) -> None:
        (self.replay or self.replay_session()).seek(t)

    def play(self, playing: bool) -> None:
        replay = self.replay
        if replay is None:
            replay = self.replay_session()
            replay.seek(replay.history.span[0])  # play the session from its start
        elif playing and replay.t >= replay.history.span[1]:
            replay.seek(replay.history.span[0])  # at the end: again from the start
        replay.playing = playing

    def set_rate(self, rate: float) -> None:
        self.rate = rate if rate in RATES else 1.0
        if self.replay is not None:
            self.replay.rate = self.rate

    def step(self, rows: int) -> None:
        (self.replay or self.replay_session()).step(rows)

    def jump(self, direction: int) -> None:
        replay = self.replay or self.replay_session()
        if not replay.jump(direction):
            way = "before" if direction < 0 else "after"
            self.note = f"No event (mode change, gesture, alarm) {way} t = {replay.t:.1f} s."

    def set_keep_running(self, keep: bool) -> None:
        self.keep_running = keep
        replay = self.replay
        if replay is None:
            return
        if keep and replay.paused_live:
            self._set_live_running(True)
            replay.paused_live = False
        elif not keep and self._live_running():
            self._set_live_running(False)
            replay.paused_live = True

    def back_to_live(self) -> None:
        """Show the live view again, resuming the simulation if the replay paused it."""
        if self.replay is not None and self.replay.paused_live and not self._live_running():
            self._set_live_running(True)
        self.replay = None

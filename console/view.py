"""A session and everything that shows it: scene, control panel, plots, notifications.

`SessionView.tick` is called by the scheduler thread every 10 ms: it advances the session,
then redraws each part at its own rate (scene poses 30 Hz, uncertainty and current 5 Hz,
trails and fixes 2 Hz, plots 6 Hz, status 4 Hz), so the cost of drawing does not depend on
the sim's dt. The slower parts are drawn on scene frames, and one tick's messages go out
as one atomic batch per client: a client gets one websocket frame per scene frame.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable
from contextlib import AbstractContextManager
from dataclasses import dataclass

import viser

from console import camera as cameras
from console.controls import Controls
from console.export import EXPORTS
from console.panels import ControlPanel
from console.replay import LoggedMoment
from console.scene import SceneView
from console.session import Session
from console.status import render_replay_status
from console.tabs import PanelActions
from console.timeline import Replay, Timeline
from sim.loop import Outputs

SCENE_PERIOD_S = 1 / 30
SLOW_PERIOD_S = 1 / 5
HISTORY_PERIOD_S = 1 / 2
PLOT_PERIOD_S = 1 / 6
STATUS_PERIOD_S = 1 / 4
# Scene frames (2 s) a reframed camera is framed again whenever it is found off its frame:
# a browser's report of its pose from before the reframe can still arrive, and following
# from it would undo the new distance.
SETTLE_FRAMES = 60


@dataclass(frozen=True)
class Audience:
    """Who watches a session: the clients to notify (and whose camera may follow), and
    the batching context of their messages (one wake-up of viser per frame, not one per
    message)."""

    clients: Callable[[], list[viser.ClientHandle]]
    atomic: Callable[[], AbstractContextManager[None]]


class Rates:
    """Due times of periodic jobs; a late job runs once, then keeps its period. Jobs run
    only on the ticks of the first (the scene's), so that one tick's messages go out as
    one websocket frame: a job due between two scene frames waits for the next (at most
    one scene period), which keeps its rate and spares each client a frame."""

    def __init__(self, periods: dict[str, float], now: float, phase: float) -> None:
        self.periods = periods
        self.due = {name: now + phase * period for name, period in periods.items()}
        self.lead = next(iter(periods))

    def take_due(self, now: float) -> set[str]:
        """The jobs due at `now` (none unless the lead job is), each moved on to its next
        due time."""
        if now < self.due[self.lead]:
            return set()
        due = {name for name, t in self.due.items() if now >= t}
        for name in due:
            period = self.periods[name]
            self.due[name] = max(self.due[name] + period, now + 0.5 * period)
        return due


class SessionView:
    def __init__(
        self,
        session: Session,
        scene: viser.SceneApi,
        gui: viser.GuiApi,
        audience: Audience,
        now: float,
        phase: float = 0.0,
    ) -> None:
        self.session = session
        self.audience = audience
        self.camera = cameras.CAMERA_CHOICES[0]
        self._reframe = False  # the camera choice changed: frame it at the next scene frame
        # Choices from viser's callback threads, applied by `tick` (the only thread that
        # changes the view): (camera, serial) so that choosing it again frames it again.
        self._requests = itertools.count()
        self._camera_request: tuple[cameras.CameraChoice, int] | None = None
        self._camera_served: tuple[cameras.CameraChoice, int] | None = None
        self._settling = 0  # scene frames left to hold a new camera choice's framing
        self.closed = False  # set on disconnect: a tick already scheduled then does nothing
        self.scene = SceneView(scene, session.submit, session.params)
        self.timeline = Timeline(session)
        self._handles_wanted = True  # the operator's choice; a replay hides them (no drags)
        self._draw_all_due = False  # the operator moved the timeline: draw every part
        actions = PanelActions(
            download=self.download,
            set_camera=self._choose_camera,
            set_handles_visible=self._show_handles,
            set_labels=self._choose_labels,
            timeline=self.timeline,
        )
        controls = Controls(
            gui, session.submit, lambda: session.params,
            tell=lambda text: self.notify("Value not taken as typed", text, "yellow"),
        )  # fmt: skip
        self.panel = ControlPanel(gui, controls, actions, session)
        self.plots = self.panel.plots
        self._labels_request = self.scene.label_choice
        self._generation = session.generation
        self._events_seen = session.n_events
        self._applied_seen = session.n_applied
        self.rates = Rates(
            {
                "scene": SCENE_PERIOD_S,
                "slow": SLOW_PERIOD_S,
                "history": HISTORY_PERIOD_S,
                "plots": PLOT_PERIOD_S,
                "status": STATUS_PERIOD_S,
            },
            now,
            phase,
        )

    def close(self) -> None:
        self.closed = True

    def tick(self, now: float, wall_dt: float) -> None:
        if self.closed:
            return
        session = self.session
        replaying = self.timeline.replay is not None
        operator_moved = self.timeline.apply(wall_dt)  # before advancing: a pause holds now
        session.advance(wall_dt)
        due = self.rates.take_due(now)
        if replaying != (self.timeline.replay is not None):
            self._show_handles(self._handles_wanted)
        self._draw_all_due |= operator_moved
        if self._draw_all_due and "scene" in due:  # an operator's move: all parts, at most
            self._draw_all_due = False  # once a scene frame (a slider drag asks every tick)
            due = set(self.rates.periods)
        if session.generation != self._generation:  # a restart: show t = 0 at once
            self._generation = session.generation
            self.panel.sync(session)
            due = set(self.rates.periods)
        if session.n_applied != self._applied_seen:  # show an operator's action at once
            self._applied_seen = session.n_applied
            due |= {"scene", "slow"}
        if self._choices_pending():  # show a camera or label choice at once
            due |= {"scene"}
        if not due:
            return  # nothing due: no batch, no wake-up of viser
        replay = self.timeline.replay
        if replay is not None and not replay.history.empty:
            with self.audience.atomic():
                self._render_replay(due, replay)
        elif session.outputs is not None:
            with self.audience.atomic():
                self._render(due, session.outputs)

    def _render(self, due: set[str], o: Outputs) -> None:
        session = self.session
        self._draw_scene(due, o)
        if "history" in due:
            self.scene.update_history(session.log, session.fixes, o.t)
        if "plots" in due:
            self.plots.update(session)
        if "status" in due:
            self.panel.refresh(session)
            self._notify_alarms()

    def _render_replay(self, due: set[str], replay: Replay) -> None:
        """The replayed moment in the live view's scene, plots and status."""
        history = replay.history
        i = history.row_at(replay.t)
        moment = history.moment(i)
        self._draw_scene(due, moment)
        if "history" in due:
            self.scene.update_history(history.log_until(i), history.fixes_until(moment.t), moment.t)
        if "plots" in due:
            log = history.log_until(i)
            self.plots.show_history(log, moment.position_mode, moment.params, history.param_changes)
        if "status" in due:
            status = render_replay_status(moment, replay, self.session)
            self.panel.refresh(self.session, status)
            self._notify_alarms()  # the live simulation's alarms, if it keeps running

    def _draw_scene(self, due: set[str], o: Outputs | LoggedMoment) -> None:
        if "scene" in due:
            self._apply_choices()
            self.scene.update_fast(o)
            self._move_cameras(o)
        if "slow" in due:
            self.scene.update_slow(o)

    def _show_handles(self, visible: bool) -> None:
        """The drag gizmos as the operator chose, hidden while replaying."""
        self._handles_wanted = visible
        self.scene.show_handles(visible and self.timeline.replay is None)

    def _choose_camera(self, name: str) -> None:
        """A viser callback thread: noted (one store), applied by the next tick."""
        self._camera_request = (cameras.CAMERAS[name], next(self._requests))

    def _choose_labels(self, choice: str) -> None:
        """A viser callback thread: noted, applied by the next tick (which also declutters
        the labels: two threads showing and hiding them left the wrong ones shown)."""
        self._labels_request = choice

    def _choices_pending(self) -> bool:
        return (
            self._camera_request is not self._camera_served
            or self._labels_request != self.scene.label_choice
        )

    def _apply_choices(self) -> None:
        request, labels = self._camera_request, self._labels_request
        if request is not None and request is not self._camera_served:
            self._camera_served = request
            self.camera, self._reframe = request[0], True
        if labels != self.scene.label_choice:
            self.scene.show_labels(labels)

    def _move_cameras(self, o: Outputs) -> None:
        """Frame each viewer's camera on a new choice, then keep it centred on its target."""
        if self._reframe:
            self._reframe, self._settling = False, SETTLE_FRAMES
        if self.camera.centre is None:
            return
        target = self.camera.centre(o)
        for client in self.audience.clients():
            camera = client.camera
            if cameras.at_viser_default(camera):  # the browser fell back to its start pose
                cameras.aim_camera(camera, self.session.scenario)
            elif self._settling > 0:
                if not cameras.framed(camera, self.camera, o):
                    cameras.frame(camera, self.camera, o)
            else:
                cameras.follow(camera, target)
        self._settling = max(self._settling - 1, 0)

    def _notify_alarms(self) -> None:
        new = self.session.n_events - self._events_seen
        self._events_seen = self.session.n_events
        events = list(self.session.events)[-new:] if new > 0 else []
        for event in events:
            if event.kind in ("alarm", "error"):
                self.notify(event.text.removeprefix("ALARM "), f"at t = {event.t:.1f} s", "red")

    def notify(self, title: str, body: str, color: str) -> None:
        for client in self.audience.clients():
            client.add_notification(title, body, color=color, auto_close_seconds=8.0)

    def download(self, kind: str, client: viser.ClientHandle | None) -> None:
        """Send one kind of download (`console.export.KINDS`) to `client`, or to every
        viewer when None. Returns at once: the export thread builds and sends it."""
        targets = [client] if client is not None else self.audience.clients()
        if not targets:
            return

        def tell(title: str, text: str) -> None:
            for target in targets:
                target.add_notification(title, text, color="yellow", auto_close_seconds=8.0)

        EXPORTS.request(self.session, kind, targets, tell, alive=lambda: not self.closed)

"""A session and everything that shows it: scene, control panel, plots, notifications.

`SessionView.tick` is called by the scheduler thread every 10 ms: it advances the session,
then redraws each part at its own rate (scene poses 30 Hz, uncertainty and current 5 Hz,
trails and fixes 2 Hz, plots 6 Hz, status 4 Hz), so the cost of drawing does not depend on
the sim's dt. One tick's messages go out as one atomic batch per client.
"""

from __future__ import annotations

import json
import math
import re
import threading
from collections.abc import Callable
from contextlib import AbstractContextManager
from dataclasses import dataclass

import numpy as np
import viser

from console.panels import CAMERA_TARGETS, ControlPanel, PanelActions
from console.plots import TelemetryPlots
from console.scene import SceneView
from console.session import Session, SessionSnapshot, Snapshot
from sim.config import Scenario, to_dict
from sim.loop import Outputs
from sim.metrics import metrics

SCENE_PERIOD_S = 1 / 30
SLOW_PERIOD_S = 1 / 5
HISTORY_PERIOD_S = 1 / 2
PLOT_PERIOD_S = 1 / 6
STATUS_PERIOD_S = 1 / 4
DOWNLOAD_TIMEOUT_S = 10.0
FOLLOW_DEAD_BAND_M = 0.05  # a followed camera lags its target by at most this
PLOTS_WIDTH_PX = 320
CONTROLS_WIDTH_PX = 350
EXPORTS = threading.Semaphore(1)  # one export at a time: CSV formatting holds the GIL


@dataclass(frozen=True)
class Audience:
    """Who watches a session: the clients to notify (and whose camera may follow), and
    the batching context of their messages (one wake-up of viser per frame, not one per
    message)."""

    clients: Callable[[], list[viser.ClientHandle]]
    atomic: Callable[[], AbstractContextManager[None]]


class Rates:
    """Due times of periodic jobs; a late job runs once, then keeps its period."""

    def __init__(self, periods: dict[str, float], now: float, phase: float) -> None:
        self.periods = periods
        self.due = {name: now + phase * period for name, period in periods.items()}

    def take_due(self, now: float) -> set[str]:
        """The jobs due at `now`, each moved on to its next due time."""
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
        self.camera_target = CAMERA_TARGETS[0]
        self.closed = False  # set on disconnect: a tick already scheduled then does nothing
        self.scene = SceneView(scene, session.submit, session.params)
        self.plots = self._add_plots(gui)
        actions = PanelActions(
            submit=session.submit,
            params=lambda: session.params,
            download=self.download,
            set_camera_target=self._set_camera_target,
            set_handles_visible=self.scene.show_handles,
            set_labels_visible=self.scene.show_labels,
        )
        self.panel = ControlPanel(gui, actions, session.scenario)
        gui.main_panel.dock_right()
        gui.main_panel.set_width(CONTROLS_WIDTH_PX)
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

    @staticmethod
    def _add_plots(gui: viser.GuiApi) -> TelemetryPlots:
        panel = gui.add_panel()
        with panel.add_tab("Telemetry", viser.Icon.CHART_LINE):
            plots = TelemetryPlots(gui)
        panel.dock_left()
        panel.set_width(PLOTS_WIDTH_PX)
        return plots

    def close(self) -> None:
        self.closed = True

    def tick(self, now: float, wall_dt: float) -> None:
        if self.closed:
            return
        session = self.session
        session.advance(wall_dt)
        due = self.rates.take_due(now)
        if session.generation != self._generation:  # a restart: show t = 0 at once
            self._generation = session.generation
            self.panel.sync(session)
            due = set(self.rates.periods)
        if session.n_applied != self._applied_seen:  # show an operator's action at once
            self._applied_seen = session.n_applied
            due |= {"scene", "slow"}
        if due and session.outputs is not None:
            with self.audience.atomic():  # nothing due: no batch, no wake-up of viser
                self._render(due, session.outputs)

    def _render(self, due: set[str], o: Outputs) -> None:
        session = self.session
        if "scene" in due:
            self.scene.update_fast(o)
            if self.camera_target == "Follow diver":
                self._follow(o.diver_p)
            elif self.camera_target == "Follow AUV":
                self._follow(o.eta[:3])
        if "slow" in due:
            self.scene.update_slow(o)
        if "history" in due:
            self.scene.update_history(session, o.t)
        if "plots" in due:
            self.plots.update(session.log, session.params)
        if "status" in due:
            self.panel.refresh(session)
            self._notify_alarms()

    def _set_camera_target(self, target: str) -> None:
        self.camera_target = target

    def _follow(self, p: np.ndarray) -> None:
        """Re-centre each viewer's camera on `p` once it is off by more than a dead band: a
        camera move costs the server about as much as the rest of a scene frame, and the
        browser answers each with a camera report, so the diver (0.1-0.3 m/s) needs it a
        few times a second rather than at the full scene rate."""
        for client in self.audience.clients():
            camera = client.camera
            if at_viser_default(camera):  # the browser fell back to its own start pose
                aim_camera(camera, self.session.scenario)
                continue
            offset = p - camera.look_at
            if offset @ offset > FOLLOW_DEAD_BAND_M**2:
                camera.position = camera.position + offset  # moves the look-at point with it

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
        """Send the session's log (kind "csv") or metrics ("metrics") to `client`, or to
        every viewer when None. Runs on the caller's thread, never the loop's; one export
        at a time (others wait), so at most one log copy and its CSV text are in memory."""
        with EXPORTS:
            request = Snapshot()
            self.session.submit(request)
            try:
                snapshot = request.reply.result(timeout=DOWNLOAD_TIMEOUT_S)
            except Exception:  # timed out, dropped from a full queue, or failed (logged)
                self.notify("Download failed", "The session did not answer: try again.", "yellow")
                return
            name, content = export(snapshot, kind)
            for target in [client] if client is not None else self.audience.clients():
                target.send_file_download(name, content, save_immediately=True)


def export(snapshot: SessionSnapshot, kind: str) -> tuple[str, bytes]:
    """(file name, content) of a session's log as CSV or its metrics as JSON."""
    stem = "auv-console-" + re.sub(r"[^A-Za-z0-9_.-]+", "_", snapshot.scenario_name)
    if kind == "csv":
        return f"{stem}-run.csv", snapshot.log.csv_text().encode()
    figures = metrics(snapshot.log, snapshot.params) if snapshot.log.n else {}
    report = {
        "scenario": snapshot.scenario_name,
        "metrics": {k: (v if math.isfinite(v) else None) for k, v in figures.items()},
        "events": [{"t": e.t, "kind": e.kind, "text": e.text} for e in snapshot.events],
        "params": to_dict(snapshot.params),
    }
    return f"{stem}-metrics.json", json.dumps(report, indent=2, default=str).encode()


def initial_camera(scenario: Scenario) -> tuple[np.ndarray, np.ndarray]:
    """(position, look_at): centred on the diver (what the default camera follows), from
    above and to the side of the diver-AUV line, far enough back to see the AUV too."""
    p = scenario.params
    diver = np.array(p.diver.p0_n, float)
    to_auv = np.array(p.initial.eta0[:3], float) - diver
    distance = float(np.clip(1.1 * np.linalg.norm(to_auv), 14.0, 40.0))
    along = to_auv / max(float(np.linalg.norm(to_auv)), 1e-9)
    side = np.array([-to_auv[1], to_auv[0], 0.0])
    side = side / np.linalg.norm(side) if np.linalg.norm(side) > 1e-6 else np.array([0, 1.0, 0])
    up = np.array([0.0, 0.0, -1.0])  # NED: up is -z
    offset = side - 0.6 * along + 0.6 * up
    return diver + distance * offset / np.linalg.norm(offset), diver


def aim_camera(camera: viser.CameraHandle, scenario: Scenario) -> None:
    """Put a viewer's camera on the initial view."""
    position, look_at = initial_camera(scenario)
    camera.up_direction = (0.0, 0.0, -1.0)
    camera.position = position
    camera.look_at = look_at  # after the position, which moves the look-at point too


def at_viser_default(camera: viser.CameraHandle) -> bool:
    """Whether a browser reports viser's built-in start position, (3, 3, 3) up to signs. A
    loaded browser can apply it (with or without its look-at point) after the server aimed
    the camera; a followed camera would then keep that close-up. No operator lands exactly
    on it."""
    return bool(np.allclose(np.abs(camera.position), 3.0))

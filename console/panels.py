"""The control panel: status, run controls, gestures, tuning, environment, session.

Every callback validates and clamps what the browser sent (`console.tuning`) and only
queues commands: the panel never touches the simulation. Values shown come from the
session's params; after a reset they are written back with `sync`.

viser runs callbacks on a thread pool: one lock serializes them (and `sync`), and each
reads its handle's value inside the lock, so the latest value is the one submitted last.
A value written by the panel itself runs no callback: a thread-local flag marks the
writing thread only, so an operator's change arriving meanwhile is never dropped.
"""

from __future__ import annotations

import functools
import threading
from collections.abc import Callable
from dataclasses import dataclass
from enum import Enum
from typing import Any

import viser

from console.session import (
    ChangeParams,
    Pause,
    Reset,
    Resume,
    Session,
    SessionCommand,
    SetSpeed,
    StepOnce,
)
from console.status import EVENTS_SHOWN, render_events, render_legend, render_status
from console.tuning import (
    ALARM_SLIDERS,
    CURRENT,
    DIVER_SWIM,
    GAIN_GROUPS,
    GUIDANCE_SLIDERS,
    MODEL_SLIDERS,
    USBL_MODELS,
    USBL_SLIDERS,
    Bounded,
    EvaluationPanel,
    ParamSlider,
    PolarVector,
)
from sim import commands as cmd
from sim.commands import GESTURE_COMMANDS, Gesture
from sim.config import PRESETS, Scenario, preset
from sim.params import SimParams

SPEEDS = {"¼": 0.25, "½": 0.5, "1": 1.0, "2": 2.0, "5": 5.0, "10": 10.0}
RUN_ACTIONS = ("Run", "Pause", "Step", "Restart")
# What the camera keeps at the centre of the view (the first is the default); the operator
# still orbits and zooms around it. The diver moves smoothly, so the view does too.
CAMERA_TARGETS = ("Follow diver", "Follow AUV", "Free")


@dataclass(frozen=True)
class GestureButton:
    gesture: Gesture
    label: str
    icon: str


GESTURE_BUTTONS = (
    GestureButton(Gesture.FOLLOW_ME, "Follow me · R1", viser.Icon.SWIMMING),
    GestureButton(Gesture.STAY, "Stay here · R2", viser.Icon.HAND_STOP),
    GestureButton(Gesture.GO_TO_SITE, "Go to site · R2", viser.Icon.FLAG),
    GestureButton(Gesture.LOOK_AT_ME, "Look at me · R3", viser.Icon.EYE),
    GestureButton(Gesture.POINT_TO_SITE, "Point to site · R3", viser.Icon.POINTER),
    GestureButton(Gesture.LEAD_THE_WAY, "Lead the way · R3", viser.Icon.ROUTE),
    GestureButton(Gesture.OK, "OK · auto heading · R3", viser.Icon.THUMB_UP),
)


def param_value(params: SimParams, path: str) -> Any:
    """The value of a dotted-path field (an enum as its value)."""
    value = functools.reduce(getattr, path.split("."), params)
    return value.value if isinstance(value, Enum) else value


def gesture_active(gesture: Gesture, position_mode: object, heading_mode: object) -> bool:
    command = GESTURE_COMMANDS[gesture]
    current = position_mode if isinstance(command, cmd.SetPositionMode) else heading_mode
    return command.mode is current


@dataclass
class VectorControl:
    """Three sliders entering one vector (speed, direction, vertical)."""

    spec: PolarVector
    handles: tuple[viser.GuiInputHandle, ...]
    last: list[float]  # the values last accepted, shown again when a bad value arrives


@dataclass
class PanelActions:
    """What the panel asks of its owner besides queuing commands."""

    submit: Callable[[SessionCommand], None]
    params: Callable[[], SimParams]  # the session's current params (read only)
    download: Callable[[str, viser.ClientHandle | None], None]  # "csv" or "metrics"
    set_camera_target: Callable[[str], None]  # one of CAMERA_TARGETS
    set_handles_visible: Callable[[bool], None]
    set_labels_visible: Callable[[bool], None]


class ControlPanel:
    def __init__(self, gui: viser.GuiApi, actions: PanelActions, base: Scenario) -> None:
        self.gui = gui
        self.actions = actions
        self.base = base
        self._scenario_name = base.name
        self.scenarios = {base.name: base} | {
            name: preset(name) for name in PRESETS if name != base.name
        }
        self.param_handles: dict[str, viser.GuiInputHandle] = {}
        self.vectors: dict[str, VectorControl] = {}
        self._status_html = ""
        self._events_html = ""
        params = actions.params()
        self._lock = threading.RLock()  # callbacks may write values that run callbacks
        self._writing = threading.local()  # .active: this thread is putting a value back
        self.status = gui.add_html("")
        self._add_run_controls()
        tabs = gui.add_tab_group()
        with tabs.add_tab("Mission", viser.Icon.SCUBA_MASK):
            self._add_mission(params)
        with tabs.add_tab("Tuning", viser.Icon.ADJUSTMENTS):
            self._add_tuning(params)
        with tabs.add_tab("World", viser.Icon.RIPPLE):
            self._add_environment(params)
        with tabs.add_tab("Data", viser.Icon.DEVICE_FLOPPY):
            self._add_session()

    # -- building ------------------------------------------------------------------------

    def _add_run_controls(self) -> None:
        run = self.gui.add_button_group("Simulation", RUN_ACTIONS)
        run.on_click(self._serialized(lambda: self._on_run(run.value)))
        speed = self.gui.add_button_group("Speed ×", tuple(SPEEDS))
        speed.on_click(self._serialized(lambda: self._on_speed(speed.value)))
        self.run_group, self.speed_group = run, speed

    def _on_run(self, action: object) -> None:
        command = {"Run": Resume(), "Pause": Pause(), "Step": StepOnce(), "Restart": Reset()}
        if isinstance(action, str) and action in command:
            self.actions.submit(command[action])

    def _on_speed(self, label: object) -> None:
        if isinstance(label, str) and label in SPEEDS:
            self.actions.submit(SetSpeed(SPEEDS[label]))

    def _add_mission(self, params: SimParams) -> None:
        with self.gui.add_folder("Diver gestures"):
            self.gesture_buttons = {}
            for spec in GESTURE_BUTTONS:
                button = self.gui.add_button(spec.label, icon=spec.icon, color="dark")
                button.on_click(self._serialized(self._gesture_callback(spec.gesture)))
                self.gesture_buttons[spec.gesture] = button
        with self.gui.add_folder("Diver swimming"):
            self._add_vector("diver_v", DIVER_SWIM, params.diver.v0_n, self._on_diver_swim)
        with self.gui.add_folder("View"):
            self._camera_target = CAMERA_TARGETS[0]
            camera = self.gui.add_dropdown("Camera", CAMERA_TARGETS)
            self._on_update(camera, lambda: self._on_camera(camera))
            self.camera_choice = camera
            handles = self.gui.add_checkbox("Drag handles (diver, site)", True)
            self._on_update(
                handles, lambda: self.actions.set_handles_visible(handles.value is True)
            )
            labels = self.gui.add_checkbox("Labels", True)
            self._on_update(labels, lambda: self.actions.set_labels_visible(labels.value is True))
            self.labels_choice = labels
            self.gui.add_html(render_legend())
        with self.gui.add_folder("Event log"):
            self.events = self.gui.add_html("")

    def _on_camera(self, handle: viser.GuiInputHandle) -> None:
        if handle.value in CAMERA_TARGETS:
            self._camera_target = handle.value
            self.actions.set_camera_target(handle.value)
        else:
            self._put_back(handle, self._camera_target)

    def _gesture_callback(self, gesture: Gesture) -> Callable[[], None]:
        return lambda: self.actions.submit(cmd.DiverGesture(gesture))

    def _add_tuning(self, params: SimParams) -> None:
        for title, sliders in GAIN_GROUPS.items():
            with self.gui.add_folder(title):
                self._add_param_sliders(sliders, params)
        with self.gui.add_folder("Guidance"):
            self._add_param_sliders(GUIDANCE_SLIDERS, params)
        with self.gui.add_folder("Alarms"):
            self._add_param_sliders(ALARM_SLIDERS, params)
        self.evaluation = EvaluationPanel(self.gui, self.actions.params, self.scenarios, self.base)

    def _add_environment(self, params: SimParams) -> None:
        with self.gui.add_folder("Ocean current"):
            self._add_vector("current", CURRENT, params.current.v_n, self._on_current)
        with self.gui.add_folder("USBL"):
            model = self.gui.add_dropdown(
                "Sensor model", USBL_MODELS, initial_value=params.sensors.usbl_model.value
            )
            self._on_update(
                model, lambda: self._on_choice(model, "sensors.usbl_model", USBL_MODELS)
            )
            self.param_handles["sensors.usbl_model"] = model
            self._add_param_sliders(USBL_SLIDERS, params)
        with self.gui.add_folder("Vehicle model"):
            self._add_param_sliders(MODEL_SLIDERS, params)

    def _add_session(self) -> None:
        with self.gui.add_folder("Scenario"):
            self.scenario_choice = self.gui.add_dropdown(
                "Preset", tuple(self.scenarios), initial_value=self.base.name
            )
            self._on_update(self.scenario_choice, self._on_scenario)
            self.description = self.gui.add_markdown(self._description(self.base))
            reset = self.gui.add_button("Reset to defaults", icon=viser.Icon.RESTORE)
            reset.on_click(
                self._serialized(lambda: self.actions.submit(Reset(self._chosen_scenario())))
            )
        with self.gui.add_folder("Recording"):
            log = self.gui.add_button("Download log (CSV)", icon=viser.Icon.FILE_SPREADSHEET)
            # downloads wait for the loop thread: outside the lock, which `sync` takes there
            log.on_click(lambda event: self.actions.download("csv", event.client))
            metrics = self.gui.add_button(
                "Download metrics (JSON)", icon=viser.Icon.REPORT_ANALYTICS
            )
            metrics.on_click(lambda event: self.actions.download("metrics", event.client))

    def _add_param_sliders(self, sliders: tuple[ParamSlider, ...], params: SimParams) -> None:
        for spec in sliders:
            value = spec.clamp(param_value(params, spec.path))
            handle = self.gui.add_slider(
                spec.label,
                spec.lo,
                spec.hi,
                spec.step,
                spec.lo if value is None else value,
                hint=spec.hint,
            )
            self._on_update(handle, self._param_callback(spec, handle))
            self.param_handles[spec.path] = handle

    def _on_update(self, handle: viser.GuiInputHandle, callback: Callable[[], None]) -> None:
        """Run `callback` when the browser (or a test) changes the value."""
        handle.on_update(self._serialized(callback))

    def _serialized(self, callback: Callable[[], None]) -> Callable[[object], None]:
        """An event handler running `callback` under the panel's lock; not when the panel
        itself puts a value back."""

        def handler(_: object) -> None:
            if getattr(self._writing, "active", False):
                return
            with self._lock:
                callback()

        return handler

    def _param_callback(
        self, spec: ParamSlider, handle: viser.GuiInputHandle
    ) -> Callable[[], None]:
        def on_update() -> None:
            value = self._accepted(
                spec, handle, lambda: param_value(self.actions.params(), spec.path)
            )
            if value is not None:
                self.actions.submit(ChangeParams({spec.path: value}))

        return on_update

    def _accepted(
        self, spec: Bounded, handle: viser.GuiInputHandle, fallback: Callable[[], object]
    ) -> float | None:
        """The handle's value clamped to spec (written back if it changed), or None after
        putting back `fallback()` when the value is not a number."""
        value = spec.clamp(handle.value)
        if value is None:
            self._put_back(handle, fallback())
            return None
        if value != handle.value:
            self._put_back(handle, value)
        return value

    def _add_vector(
        self,
        key: str,
        spec: PolarVector,
        v_n: tuple[float, float, float],
        on_change: Callable[[tuple[float, float, float]], None],
    ) -> None:
        bounds = (spec.speed, spec.direction, spec.vertical)
        shown = spec.from_ned(v_n)
        vector = VectorControl(
            spec,
            tuple(
                self.gui.add_slider(b.label, b.lo, b.hi, b.step, v, hint=b.hint)
                for b, v in zip(bounds, shown, strict=True)
            ),
            list(shown),
        )
        self.vectors[key] = vector

        def on_update() -> None:
            values = [
                self._accepted(b, h, lambda i=i: vector.last[i])
                for i, (b, h) in enumerate(zip(bounds, vector.handles, strict=True))
            ]
            v = spec.to_ned(*values)
            if v is not None:
                vector.last[:] = values
                on_change(v)

        for handle in vector.handles:
            self._on_update(handle, on_update)

    def _on_current(self, v_n: tuple[float, float, float]) -> None:
        self.actions.submit(ChangeParams({"current.v_n": v_n}))

    def _on_diver_swim(self, v_n: tuple[float, float, float]) -> None:
        self.actions.submit(cmd.SetDiverVelocity(v_n))

    def _on_choice(self, handle: viser.GuiInputHandle, path: str, options: tuple) -> None:
        if handle.value in options:
            self.actions.submit(ChangeParams({path: handle.value}))
        else:
            self._put_back(handle, param_value(self.actions.params(), path))

    def _chosen_scenario(self) -> Scenario:
        return self.scenarios[self._scenario_name]

    def _put_back(self, handle: viser.GuiInputHandle, value: object) -> None:
        """Show `value` again without treating it as an operator's change."""
        self._writing.active = True
        try:
            handle.value = value
        finally:
            self._writing.active = False

    def _on_scenario(self) -> None:
        name = self.scenario_choice.value
        if name not in self.scenarios:
            self._put_back(self.scenario_choice, self._scenario_name)
            return
        self._scenario_name = name
        self.actions.submit(Reset(self.scenarios[name]))

    @staticmethod
    def _description(scenario: Scenario) -> str:
        return f"**{scenario.name}**: {scenario.description}"

    # -- refreshing (loop thread) --------------------------------------------------------

    def sync(self, session: Session) -> None:
        """Show the session's params after a reset."""
        with self._lock:
            self._sync(session)

    def _sync(self, session: Session) -> None:
        params = session.params
        for path, handle in self.param_handles.items():
            self._put_back(handle, param_value(params, path))
        for key, v_n in (("current", params.current.v_n), ("diver_v", params.diver.v0_n)):
            vector = self.vectors[key]
            vector.last[:] = vector.spec.from_ned(v_n)
            for handle, value in zip(vector.handles, vector.last, strict=True):
                self._put_back(handle, value)
        self.description.content = self._description(session.scenario)

    def refresh(self, session: Session) -> None:
        """Status block, gesture highlights and the event log."""
        status = render_status(session)
        if status != self._status_html:
            self.status.content = self._status_html = status
        g = session.state.guidance
        for gesture, button in self.gesture_buttons.items():
            color = "teal" if gesture_active(gesture, g.position_mode, g.heading_mode) else "dark"
            if button.color != color:
                button.color = color
        events = render_events(list(session.events)[-EVENTS_SHOWN:])
        if events != self._events_html:
            self.events.content = self._events_html = events
        self.evaluation.refresh(session)

"""Driving the GUI handles from Python (viser fires callbacks with client=None): gestures
retask guidance, sliders change params in the running sim, bad values are clamped or
ignored, resets write the params back, downloads carry the log and metrics."""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import re
import threading
import time
from collections import Counter
from collections.abc import Iterator
from types import SimpleNamespace

import numpy as np
import pytest
import viser
from console_testing import (
    TIMEOUT_S,
    VirtualClock,
    blow_up,
    offline_view,
    wait_until,
    ws_client_module,
)
from viser import UploadedFile
from viser._messages import GuiUpdateMessage

import console.camera as cameras
import console.export as export_module
import console.view as view_module
from console.camera import CAMERAS, initial_camera
from console.export import export
from console.panels import PAUSED_OPTIONS, RUN_OPTIONS, SPEEDS
from console.plots import PLOT_WINDOW_S, PLOTS, plotted
from console.scheduler import Scheduler
from console.session import EVENTS_KEPT, Reset, SessionCommand, Snapshot
from console.status import EVENTS_SHOWN
from console.tabs.mission import GESTURE_BUTTONS
from console.view import Audience, SessionView
from sim import commands as cmd
from sim.commands import Gesture
from sim.config import PRESETS, load_file, load_text, preset
from sim.log import COLUMNS
from sim.params import HeadingMode, Localisation, PositionMode, UsblModel


@pytest.fixture
def view() -> Iterator[SessionView]:
    with offline_view() as v:
        yield v


@pytest.fixture
def clock() -> VirtualClock:
    return VirtualClock()


def slider(view: SessionView, path: str):
    return view.panel.param_handles[path]


def test_gesture_buttons_retask_guidance_and_light_up(
    view: SessionView, clock: VirtualClock
) -> None:
    clock.run(view, 1.0)
    buttons = view.panel.mission.gesture_buttons
    buttons[Gesture.GO_TO_SITE].value = True  # a click
    buttons[Gesture.POINT_TO_SITE].value = True
    clock.run(view, 0.5)
    g = view.session.state.guidance
    assert (g.position_mode, g.heading_mode) == (PositionMode.GO_TO, HeadingMode.FACE_SITE)
    assert buttons[Gesture.GO_TO_SITE].color == "teal"
    assert buttons[Gesture.FOLLOW_ME].color == "dark"
    o = view.session.outputs
    to_go = np.linalg.norm(o.eta[:3] - np.array(view.session.params.guidance.site_n))
    shown = re.search(r"R2 · going to the site, ([0-9.]+) m to go", view.panel.status.content)
    assert shown is not None  # drawn at 4 Hz: at most 0.25 s (0.2 m at full speed) ago
    assert float(shown[1]) == pytest.approx(to_go, abs=0.25)
    assert "R3 · face the site" in view.panel.status.content
    log = view.panel.events.log.content  # in the words of the buttons and the status
    assert "gesture ‘go to site’: R2 · go to the site, R3 · approach, then face the site" in log
    assert "gesture ‘point to site’: R2 · go to the site, R3 · face the site" in log
    assert "go_to" not in log and "face_site" not in log
    lit = {g for g, b in buttons.items() if b.color == "teal"}
    assert lit == {Gesture.GO_TO_SITE, Gesture.POINT_TO_SITE}  # one per group
    assert all(button.hint for button in buttons.values())  # each says what it does


def test_a_gain_slider_changes_the_running_sim(view: SessionView, clock: VirtualClock) -> None:
    clock.run(view, 0.2)
    slider(view, "gains.k_p").value = 0.7
    slider(view, "gains.k_omega").value = 2.5
    clock.run(view, 0.1)
    gains = view.session.params.gains
    assert (gains.k_p, gains.k_omega) == (0.7, 2.5)
    assert view.session.outputs is not None and view.session.outputs.params.gains.k_p == 0.7


@pytest.mark.parametrize(
    ("sent", "expected_k_p"),
    [(99.0, 5.0), (-3.0, 0.01), (math.nan, None), (math.inf, None)],
)
def test_out_of_range_values_are_clamped_and_non_numbers_ignored(
    view: SessionView, clock: VirtualClock, sent: float, expected_k_p: float | None
) -> None:
    told: list[tuple[str, str]] = []
    view.notify = lambda title, text, color: told.append((title, text))  # type: ignore[method-assign]
    before = view.session.params.gains.k_p
    handle = slider(view, "gains.k_p")
    handle.value = sent
    clock.run(view, 0.1)
    k_p = view.session.params.gains.k_p
    assert k_p == (before if expected_k_p is None else expected_k_p)
    assert handle.value == k_p  # the browser is shown what the server took, and told so:
    wrong = "outside" if expected_k_p is not None else "not a number in"
    assert told == [("Value not taken as typed", f"k_p [1/s]: {sent:g} is {wrong} 0.01 to 5; "
                     f"{k_p:g} is used.")]  # fmt: skip
    handle.value = 0.5  # in range: taken as typed, nothing told
    assert len(told) == 1


def test_current_sliders_set_the_current_vector(view: SessionView, clock: VirtualClock) -> None:
    speed, towards, vertical = view.panel.controls.vectors["current"].handles
    speed.value, towards.value, vertical.value = 0.4, 90.0, 5.0  # vertical is clamped
    clock.run(view, 0.1)
    np.testing.assert_allclose(view.session.params.current.v_n, (0.0, 0.4, 0.2), atol=1e-12)
    np.testing.assert_allclose(view.session.outputs.current, (0.0, 0.4, 0.2), atol=1e-12)


def test_a_bad_vector_component_puts_back_the_last_good_one(
    view: SessionView, clock: VirtualClock
) -> None:
    speed, towards, _ = view.panel.controls.vectors["current"].handles
    towards.value = 90.0
    clock.run(view, 0.1)
    towards.value = math.nan
    speed.value = 0.3
    clock.run(view, 0.1)
    assert towards.value == 90.0
    np.testing.assert_allclose(view.session.params.current.v_n, (0.0, 0.3, 0.0), atol=1e-12)


def test_diver_swim_sliders_set_the_diver_velocity(view: SessionView, clock: VirtualClock) -> None:
    speed, heading, depth_rate = view.panel.controls.vectors["diver_v"].handles
    speed.value, heading.value, depth_rate.value = 0.5, 180.0, 0.1
    clock.run(view, 0.1)
    np.testing.assert_allclose(view.session.state.diver.v_n, (-0.5, 0.0, 0.1), atol=1e-12)


def test_radius_model_noise_and_sensor_model(view: SessionView, clock: VirtualClock) -> None:
    slider(view, "guidance.r_safe").value = 6.5
    slider(view, "sensors.sigma_xyz").value = 1.2
    slider(view, "sensors.dropout_prob").value = 0.3
    slider(view, "model_error").value = 0.25
    view.panel.param_handles["sensors.usbl_model"].value = "realistic"
    clock.run(view, 0.5)
    p = view.session.params
    assert (p.guidance.r_safe, p.sensors.sigma_xyz, p.sensors.dropout_prob) == (6.5, 1.2, 0.3)
    assert (p.model_error, p.sensors.usbl_model) == (0.25, UsblModel.REALISTIC)
    assert view.scene.path.scale == (6.5, 6.5, 1.0)  # the drawn path follows r_safe


def test_the_localisation_is_chosen_by_its_name(view: SessionView, clock: VirtualClock) -> None:
    choice = view.panel.param_handles["sensors.localisation"]
    assert choice.options == ("USBL", "LBL", "range only", "camera") and choice.value == "USBL"
    choice.value = "range only"
    clock.run(view, 0.3)
    assert view.session.params.sensors.localisation is Localisation.RANGE_ONLY
    choice.value = "range_only"  # the scenario file's word is not an option: put back
    clock.run(view, 0.1)
    assert choice.value == "range only"
    view.session.submit(Reset(preset("paper")))  # another scenario: its USBL, by its name
    clock.run(view, 0.3)
    assert choice.value == "USBL"


def test_unknown_choices_are_put_back(view: SessionView, clock: VirtualClock) -> None:
    model = view.panel.param_handles["sensors.usbl_model"]
    model.value = "sonar-from-the-future"
    view.panel.speed_group.value = "1000"
    view.panel.run_group.value = "Explode"
    view.panel.mission.camera_choice.value = "Follow AUV"
    view.panel.mission.camera_choice.value = "Orbit the moon"
    clock.run(view, 0.1)
    assert model.value == "paper" and view.session.params.sensors.usbl_model is UsblModel.PAPER
    assert view.camera.name == view.panel.mission.camera_choice.value == "Follow AUV"
    assert view.session.speed == 1.0 and not view.session.paused


def test_run_controls(view: SessionView, clock: VirtualClock) -> None:
    view.panel.speed_group.value = "5"
    clock.run(view, 1.0)
    assert view.session.speed == SPEEDS["5"]
    assert view.session.state.t == pytest.approx(5.0, abs=0.02)
    for label in SPEEDS:  # the status writes the speed as its button does
        view.panel.speed_group.value = label
        clock.run(view, 0.3)
        assert f">{label}×<" in view.panel.status.content, label
        assert view.panel.speed_group.label == f"Speed ×{label}"  # viser lights no button
    view.panel.run_group.value = "Pause"
    clock.run(view, 0.5)
    k = view.session.state.k
    view.panel.run_group.value = "Step"
    clock.run(view, 0.5)
    assert view.session.state.k == k + 1
    assert view.panel.run_group.options == PAUSED_OPTIONS and "PAUSED" in view.panel.status.content
    view.panel.run_group.value = "Restart"
    clock.run(view, 0.3)
    assert view.session.state.k == 0 and view.session.paused
    assert "PAUSED" in view.panel.status.content  # a restart keeps the pause, and says so
    view.panel.run_group.value = "Run"
    clock.run(view, 0.3)
    assert view.panel.run_group.options == RUN_OPTIONS and "RUNNING" in view.panel.status.content


def test_a_preset_resets_the_sim_and_the_sliders(view: SessionView, clock: VirtualClock) -> None:
    slider(view, "gains.k_p").value = 3.0
    clock.run(view, 0.5)
    assert "strong_current" in PRESETS
    view.panel.data.scenario_choice.value = "strong_current"
    clock.run(view, 0.1)
    session = view.session
    assert session.scenario.name == "strong_current" and session.state.t < 0.2
    assert session.params.current.v_n == (0.0, 0.35, 0.0)
    assert slider(view, "gains.k_p").value == session.params.gains.k_p != 3.0
    assert view.panel.controls.vectors["current"].handles[0].value == pytest.approx(0.35)
    view.panel.data.scenario_choice.value = "no-such-preset"
    clock.run(view, 0.1)
    assert session.scenario.name == "strong_current"


class StandInViewer:
    """A viewer that keeps its downloads and notices (no browser, nothing backed up)."""

    def __init__(self) -> None:
        self.files: dict[str, bytes] = {}
        self.notices: list[str] = []

    def send_file_download(self, name: str, content: bytes, **_: object) -> None:
        self.files[name] = content

    def add_notification(self, title: str, body: str, **_: object) -> None:
        self.notices.append(title)


@pytest.fixture
def no_backlog(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(export_module, "backlog_bytes", lambda client: 0)


@contextlib.contextmanager
def ticking(view: SessionView) -> Iterator[None]:
    scheduler = Scheduler()
    scheduler.add(view)
    scheduler.start()
    try:
        yield
    finally:
        scheduler.stop()


def test_downloads_carry_the_log_and_the_metrics(no_backlog: None) -> None:
    with offline_view() as view:
        viewer = StandInViewer()
        view.audience = Audience(lambda: [viewer], view.audience.atomic)  # type: ignore[list-item]
        view.camera = CAMERAS["Free"]  # this stand-in viewer has no camera to move
        with ticking(view):
            assert wait_until(lambda: view.session.state.t > 1.0)
            view.download("csv", None)
            assert wait_until(lambda: len(viewer.files) == 1)  # one at a time for a viewer
            view.download("metrics", None)
            assert wait_until(lambda: len(viewer.files) == 2)
    received = viewer.files
    csv_name = next(n for n in received if n.endswith(".csv"))
    header, *rows = received[csv_name].decode().splitlines()
    assert [h.split(" [")[0] for h in header.split(",")] == list(COLUMNS)
    assert len(rows) >= 10
    report = json.loads(received[next(n for n in received if n.endswith(".json"))])
    assert report["scenario"]["name"] == "paper"
    assert report["metrics"]["duration_s"] > 0.9
    assert load_text(json.dumps(report), "json").params == view.session.params  # a scenario


def test_export_of_an_empty_log_is_valid(view: SessionView) -> None:
    request = Snapshot()
    view.session.submit(request)
    view.session.advance(0.0)
    name, content = export(request.reply.result(), "metrics")
    assert name.endswith(".json") and json.loads(content)["metrics"] == {}


def test_a_fault_is_shown_and_restart_recovers(view: SessionView, clock: VirtualClock) -> None:
    clock.run(view, 0.5)
    blow_up(view.session)
    clock.run(view, 0.5)
    status = view.panel.status.content
    assert "Simulation stopped" in status and "numerical fault" in status
    assert "simulation stopped" in view.panel.events.log.content
    view.panel.run_group.value = "Restart"
    clock.run(view, 0.5)
    assert view.session.fault is None and view.session.state.t > 0.3
    assert "Simulation stopped" not in view.panel.status.content


def test_a_restart_while_paused_shows_t0_at_once(view: SessionView, clock: VirtualClock) -> None:
    start = view.session.outputs.eta[:3].copy()
    view.panel.run_group.value = "Pause"
    clock.run(view, 0.1)
    for _ in range(30):
        view.panel.run_group.value = "Step"
        clock.run(view, 0.02)
    clock.run(view, 0.3)  # a status refresh
    assert view.session.state.k == 30 and "0.30 s" in view.panel.status.content  # 10 ms shown
    view.panel.run_group.value = "Restart"
    clock.run(view, 0.02)  # one tick past the restart: no step, no periodic redraw due
    session = view.session
    assert session.paused and session.state.k == 0 and session.outputs.t == 0.0
    assert "0.00 s" in view.panel.status.content
    np.testing.assert_allclose(view.scene.auv.position, start)
    assert session.log.n == 0  # the preview of t = 0 is not a step


def test_while_paused_a_drag_and_a_change_are_drawn_at_once(
    view: SessionView, clock: VirtualClock
) -> None:
    view.panel.run_group.value = "Pause"
    clock.run(view, 0.1)
    k = view.session.state.k
    view.session.submit(cmd.MoveDiver((7.0, 14.0, 20.0)))
    slider(view, "guidance.r_safe").value = 6.5
    clock.run(view, 0.02)
    np.testing.assert_allclose(view.scene.diver.position, (7.0, 14.0, 20.0))
    assert view.scene.path.scale == (6.5, 6.5, 1.0)
    assert view.session.state.k == k  # drawn, not stepped


def test_the_status_and_the_plots_are_sent_again_only_when_they_changed(
    view: SessionView, clock: VirtualClock, monkeypatch: pytest.MonkeyPatch
) -> None:
    interface = view.panel.status._impl.gui_api._websock_interface
    sent: list[GuiUpdateMessage] = []
    queue = interface.queue_message

    def record(message) -> None:
        if isinstance(message, GuiUpdateMessage):
            sent.append(message)
        queue(message)

    monkeypatch.setattr(interface, "queue_message", record)
    watched = {view.panel.status._impl.uuid: "status"}
    watched |= {handle._impl.uuid: "plot" for handle in view.plots.handles}

    def resent() -> Counter[str]:
        return Counter(
            watched[m.uuid]
            for m in sent
            if m.uuid in watched and {"content", "data"} & set(m.updates)
        )

    clock.run(view, 1.0)
    assert resent()["status"] >= 3 and resent()["plot"] >= 5 * 5  # 4 Hz, 6 Hz, running
    view.panel.run_group.value = "Pause"
    clock.run(view, 0.5)  # the status says PAUSED
    sent.clear()
    clock.run(view, 2.0)  # paused: the same text and the same curves
    assert resent() == Counter()
    view.panel.run_group.value = "Run"
    clock.run(view, 1.0)
    assert resent()["status"] >= 3 and resent()["plot"] >= 5 * 5


def test_a_restart_shows_its_t0_in_the_plots_and_clears_the_event_log(
    view: SessionView, clock: VirtualClock
) -> None:
    start_range = view.session.outputs.range
    clock.run(view, 2.0)
    ranges = plotted(view.plots.handles[0])[1]
    assert len(ranges) > 10 and np.all(ranges > 0)
    view.panel.run_group.value = "Pause"
    clock.run(view, 0.1)
    view.panel.run_group.value = "Restart"
    clock.run(view, 0.5)
    shown = [h for h in view.plots.handles if h.visible]
    assert len(shown) >= 5
    for handle in shown:  # the new run's t = 0, not the old curves nor zeros
        np.testing.assert_allclose(plotted(handle)[0], (-0.1, 0.0))
        assert handle.data[0][-1] == pytest.approx(PLOT_WINDOW_S)  # the window's edge,
        assert all(np.isnan(y[-1]) for y in handle.data[1:])  # a point with no values
    np.testing.assert_allclose(plotted(view.plots.handles[0])[1], start_range)
    assert [e.text for e in view.session.events] == ["reset: scenario paper"]
    assert "paused" not in view.panel.events.log.content


def test_in_r2_the_plots_show_the_distance_to_the_goal_and_say_what_does_not_apply(
    view: SessionView, clock: VirtualClock
) -> None:
    clock.run(view, 1.0)
    plots = view.plots
    by_title = {spec.title: i for i, spec in enumerate(PLOTS)}
    goal, path = by_title["Distance to the R2 goal [m]"], by_title["Path error |e_p| [m]"]
    assert not plots.handles[goal].visible and plots.notes[goal].visible
    assert "only in R2" in plots.notes[goal].content
    view.panel.mission.gesture_buttons[Gesture.GO_TO_SITE].value = True
    clock.run(view, 2.0)
    o = view.session.outputs
    site = np.array(view.session.params.guidance.site_n)
    t, to_goal = plotted(plots.handles[goal])
    assert plots.handles[goal].visible and not plots.notes[goal].visible
    assert to_goal[-1] == pytest.approx(np.linalg.norm(o.eta[:3] - site), abs=0.5)
    assert t[0] > -2.0  # only since the gesture, not the R1 stretch before it
    assert not plots.handles[path].visible and "only in R1" in plots.notes[path].content


def test_swimming_a_scripted_diver_takes_it_over() -> None:
    with offline_view("survey_legs") as view:
        clock = VirtualClock()
        speed, heading, depth_rate = view.panel.controls.vectors["diver_v"].handles
        speed.value, heading.value, depth_rate.value = 0.0, 0.0, 0.2
        clock.run(view, 3.0)
        assert view.session.params.diver.motion == "constant"
        np.testing.assert_allclose(view.session.outputs.diver_v, (0.0, 0.0, 0.2), atol=1e-12)


def test_the_labels_checkbox_hides_and_shows_the_labels(
    view: SessionView, clock: VirtualClock
) -> None:
    labels = view.scene.labels
    view.panel.mission.labels_choice.value = "Off"
    clock.run(view, 0.05)
    assert labels and not any(label.label.visible for label in labels.values())
    view.panel.mission.labels_choice.value = "Main"
    clock.run(view, 0.05)
    shown = {name for name, label in labels.items() if label.label.visible}
    assert shown == {"/auv", "/diver", "/site"}
    view.panel.mission.labels_choice.value = "All"
    clock.run(view, 0.05)
    assert all(label.label.visible for label in labels.values())


def test_camera_and_label_choices_change_the_view_only_on_its_tick(
    view: SessionView, clock: VirtualClock
) -> None:
    """The controls' callbacks run on viser's threads while the scheduler thread draws
    (and declutters the labels, and frames the camera): they only note the choice."""
    clock.run(view, 0.05)
    labels = view.scene.labels
    view.panel.mission.labels_choice.value = "Off"
    view.panel.mission.camera_choice.value = "Follow AUV"
    assert all(label.label.visible for label in labels.values())  # not yet: on the tick
    assert view.camera.name == "Diver and AUV" and view.scene.label_choice == "All"
    clock.run(view, 0.01)  # the next tick, whatever is due
    assert not any(label.label.visible for label in labels.values())
    assert view.camera.name == "Follow AUV"


def test_a_camera_back_at_viser_default_pose_is_aimed_again(view: SessionView) -> None:
    """A loaded browser may apply viser's own start pose after the server aimed it."""
    position, look_at = initial_camera(view.session.scenario)
    clock = VirtualClock()
    for half_applied_look_at in (np.zeros(3), look_at):  # both seen in a loaded chromium
        camera = SimpleNamespace(position=np.array([3.0, 3.0, -3.0]), look_at=half_applied_look_at)
        view.audience = Audience(lambda c=camera: [SimpleNamespace(camera=c)], view.audience.atomic)
        clock.run(view, 0.1)
        np.testing.assert_allclose(camera.look_at, look_at)
        np.testing.assert_allclose(camera.position, position)


def test_a_chosen_view_after_top_down_looks_obliquely_again(view: SessionView) -> None:
    """ "Top-down" puts the camera straight above; the next choice brings it back to an
    oblique view round the same bearing (it kept looking straight down), while an oblique
    or a level view the operator orbited to keeps its bearing."""
    o = view.session.outputs
    camera = SimpleNamespace(position=np.array([-10.0, 0.0, -1.0]), look_at=np.zeros(3))

    def elevation_and_bearing() -> tuple[float, float]:
        d = camera.position - camera.look_at
        return (math.degrees(math.atan2(-d[2], math.hypot(d[0], d[1]))),
                math.degrees(math.atan2(d[1], d[0])))  # fmt: skip

    cameras.frame(camera, CAMERAS["Top-down (Fig. 6)"], o)
    assert elevation_and_bearing()[0] > 85.0
    cameras.frame(camera, CAMERAS["Diver and AUV"], o)
    assert elevation_and_bearing()[0] == pytest.approx(cameras.OBLIQUE_ELEVATION)
    for elevation, bearing in ((50.0, 120.0), (-20.0, 30.0)):
        e, b = math.radians(elevation), math.radians(bearing)
        camera.position = camera.look_at + 20 * np.array(
            [math.cos(e) * math.cos(b), math.cos(e) * math.sin(b), -math.sin(e)]
        )
        cameras.frame(camera, CAMERAS["Follow diver"], o)
        kept = elevation if elevation > 5.0 else cameras.OBLIQUE_ELEVATION
        np.testing.assert_allclose(elevation_and_bearing(), (kept, bearing), atol=1e-9)


def test_following_translates_the_camera_as_viser_s_own_setter_does() -> None:
    """`console.camera.translate` (the follow's lean move) leaves a real client's camera
    state as viser's position setter does, orientation included, and sends the same
    messages."""
    ws = ws_client_module()
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    done = threading.Event()

    async def hold() -> None:  # a connected client, closed before the server stops
        client = await ws.connect(f"ws://127.0.0.1:{server.get_port()}")
        while not done.is_set():
            await client.receive_for(0.05)
        await client.close()

    holder = threading.Thread(target=asyncio.run, args=(hold(),), daemon=True)
    holder.start()
    try:
        assert wait_until(lambda: len(server.get_clients()) == 1)
        camera = next(iter(server.get_clients().values())).camera
        state = camera._state
        sent: list[object] = []
        state.client._websock_connection.queue_message = sent.append  # type: ignore[method-assign]
        offset = np.array([0.3, -0.2, 0.1])
        outcomes = []
        for move in (lambda: setattr(camera, "position", camera.position + offset),
                     lambda: cameras.translate(camera, offset)):  # fmt: skip
            cameras.place(camera, np.array([12.0, 4.0, -9.0]), np.array([1.0, 2.0, 3.0]))
            wxyz, sent[:] = state.wxyz.copy(), []
            move()
            np.testing.assert_allclose(state.wxyz, wxyz, atol=1e-12)  # a translation keeps it
            messages = [(type(m).__name__, m.initial) for m in sent]
            vectors = [getattr(m, "position", getattr(m, "look_at", None)) for m in sent]
            outcomes.append((messages, np.concatenate([state.position, state.look_at, *vectors])))
        (sent_by_viser, by_viser), (sent_by_ours, ours) = outcomes
        assert sent_by_ours == sent_by_viser == [
            ("SetCameraPositionMessage", False), ("SetCameraLookAtMessage", False)
        ]  # fmt: skip
        np.testing.assert_allclose(ours, by_viser, atol=1e-12)
    finally:
        done.set()
        holder.join(timeout=5.0)
        server.stop()


def test_the_latest_of_concurrent_slider_moves_wins(view: SessionView, clock: VirtualClock) -> None:
    """viser runs callbacks on a thread pool: a callback preempted between reading the
    value and submitting it must not submit an older value after a newer one."""
    handle = slider(view, "gains.k_p")
    submit = view.panel.controls.submit
    read = threading.Event()

    def slow_submit(command: SessionCommand) -> None:
        if threading.current_thread().name == "first":  # preempted after reading 0.3
            read.set()
            time.sleep(0.05)
        submit(command)

    view.panel.controls.submit = slow_submit
    first = threading.Thread(target=lambda: setattr(handle, "value", 0.3), name="first")
    second = threading.Thread(target=lambda: setattr(handle, "value", 0.6))
    first.start()
    assert read.wait(5.0)
    second.start()
    for thread in (first, second):
        thread.join()
    clock.run(view, 0.05)
    assert handle.value == 0.6 and view.session.params.gains.k_p == 0.6


def test_a_change_during_a_sync_on_another_thread_is_kept(
    view: SessionView, clock: VirtualClock
) -> None:
    handle = slider(view, "gains.k_p")
    view.panel.controls.writing.active = True  # the loop thread is putting values back...
    thread = threading.Thread(target=lambda: setattr(handle, "value", 0.8))
    thread.start()  # ...while an operator moves k_p
    thread.join()
    view.panel.controls.writing.active = False
    clock.run(view, 0.05)
    assert view.session.params.gains.k_p == 0.8


def test_a_closed_view_no_longer_ticks(view: SessionView, clock: VirtualClock) -> None:
    clock.run(view, 0.1)
    view.close()
    k = view.session.state.k
    clock.run(view, 0.1)
    assert view.session.state.k == k


def test_one_export_at_a_time_and_one_in_flight_per_viewer(
    view: SessionView, monkeypatch: pytest.MonkeyPatch, no_backlog: None
) -> None:
    running: list[int] = []
    peak: list[int] = []

    def slow_export(snapshot: object, kind: str, when: object = None) -> tuple[str, bytes]:
        running.append(1)
        peak.append(len(running))
        time.sleep(0.2)
        running.pop()
        return "run.csv", b""

    monkeypatch.setattr(export_module, "export", slow_export)
    viewers = [StandInViewer() for _ in range(4)]
    with ticking(view):
        for viewer in viewers:
            for _ in range(3):  # a viewer's repeats while its export is under way
                view.download("csv", viewer)  # type: ignore[arg-type]
        assert wait_until(lambda: all(v.files for v in viewers))
    assert peak == [1, 1, 1, 1]  # four exports, never two at once
    for viewer in viewers:
        assert viewer.notices == ["Download already under way"] * 2


def test_a_download_for_a_closed_tab_does_not_delay_another_tabs(
    view: SessionView, no_backlog: None
) -> None:
    """The one export thread waited DOWNLOAD_TIMEOUT_S (10 s) for the snapshot of a
    session whose tab had closed (no scheduler advances it): every other download waited."""
    gone_viewer, viewer = StandInViewer(), StandInViewer()
    with offline_view() as gone, ticking(view):
        gone.download("events", gone_viewer)  # type: ignore[arg-type]
        gone.close()  # the tab closes while its export waits for its session
        view.download("events", viewer)  # type: ignore[arg-type]
        assert wait_until(lambda: viewer.files, timeout_s=3.0)
    assert gone_viewer.files == {} and gone_viewer.notices == []


class LockCheckedExports(export_module.Exports):
    """Exports that note each change of its counters made without holding its lock."""

    def __init__(self) -> None:
        self.unlocked: list[str] = []
        super().__init__()

    def __setattr__(self, name: str, value: object) -> None:
        if name in ("sent", "refused") and hasattr(self, name) and not self._lock.locked():
            self.unlocked.append(name)
        super().__setattr__(name, value)


def test_export_counters_change_under_the_lock(
    view: SessionView, monkeypatch: pytest.MonkeyPatch, no_backlog: None
) -> None:
    """Presses count refusals on viser's pool threads, the export thread counts what it
    sent: `+=` on either without the lock can lose a count (the hostile test's exact sum)."""
    exports = LockCheckedExports()
    monkeypatch.setattr(view_module, "EXPORTS", exports)
    second_press_made = threading.Event()

    def held_export(snapshot: object, kind: str, when: object = None) -> tuple[str, bytes]:
        second_press_made.wait(TIMEOUT_S)  # else the first may be sent before the second
        return "events.csv", b""

    monkeypatch.setattr(export_module, "export", held_export)
    viewer = StandInViewer()
    with ticking(view):
        view.download("events", viewer)  # type: ignore[arg-type]
        view.download("events", viewer)  # type: ignore[arg-type]
        second_press_made.set()
        assert wait_until(lambda: exports.sent == 1 and exports.idle())
    assert exports.refused == 1 and exports.unlocked == []


def test_an_export_is_held_back_while_a_viewer_has_not_taken_the_last(
    view: SessionView, monkeypatch: pytest.MonkeyPatch
) -> None:
    viewer = StandInViewer()
    monkeypatch.setattr(
        export_module, "backlog_bytes", lambda c: export_module.MAX_BACKLOG_BYTES + 1
    )
    with ticking(view):
        view.download("csv", viewer)  # type: ignore[arg-type]
        time.sleep(0.3)
    assert viewer.files == {} and viewer.notices == ["Download held back"]


def saved_scenario(view: SessionView) -> tuple[str, bytes]:
    request = Snapshot()
    view.session.submit(request)
    view.session.advance(0.0)
    return export(request.reply.result(), "scenario")


def test_save_scenario_round_trips_and_load_scenario_refuses_a_bad_file(
    view: SessionView, clock: VirtualClock, tmp_path
) -> None:
    slider(view, "gains.k_p").value = 0.37
    view.panel.controls.vectors["current"].handles[0].value = 0.4
    clock.run(view, 0.2)
    tuned = view.session.params
    name, content = saved_scenario(view)
    assert name.startswith("paper-") and name.endswith("-scenario.toml")
    (tmp_path / name).write_bytes(content)
    assert load_file(tmp_path / name).params == tuned  # what auv-sim validate/run read
    data = view.panel.data
    bad = content.decode().replace("k_p = 0.37", "k_p = -4.0").replace("seed =", "sed =")
    data._on_upload(UploadedFile("bad.toml", bad.encode()))
    clock.run(view, 0.2)
    shown = data.load_result.content
    assert "nothing changed" in shown and "k_p" in shown and "sed" in shown
    assert view.session.params == tuned and view.session.state.t > 0.1  # not restarted
    view.panel.run_group.value = "Pause"
    slider(view, "gains.k_p").value = 1.5
    clock.run(view, 0.2)
    data._on_upload(UploadedFile("tuned.toml", content))
    clock.run(view, 0.2)
    assert view.session.params == tuned and view.session.state.k == 0  # identical, from t = 0
    assert (
        slider(view, "gains.k_p").value == 0.37 and "Loaded tuned.toml" in data.load_result.content
    )


def test_the_metrics_download_holds_a_scenario_that_loads(view: SessionView, clock) -> None:
    clock.run(view, 1.0)
    request = Snapshot()
    view.session.submit(request)
    view.session.advance(0.0)
    _, content = export(request.reply.result(), "metrics")
    assert load_text(content, "json").params == view.session.params


def test_help_explains_every_gesture_plot_and_legend_symbol(view: SessionView) -> None:
    text = " ".join(view.panel.help.text.content.split())
    for button in GESTURE_BUTTONS:
        assert button.label.split(" · ")[0] in text, button.label
    for symbol in ("p_d(γ)", "p_d(γ_d)", "|R_e|", "3σ", "|e_p|", "γ − γ_d", "V̂_c", "r_safe"):
        assert symbol in text, symbol
    assert "Cooperation between Humans and Robots Underwater" in text
    assert "Keyboard shortcuts are not available" in text


def test_the_event_log_names_changes_as_the_ui_does_with_units(
    view: SessionView, clock: VirtualClock
) -> None:
    slider(view, "sensors.sigma_xyz").value = 1.5
    speed, towards, _ = view.panel.controls.vectors["current"].handles
    speed.value, towards.value = 0.4, -34.0
    clock.run(view, 0.5)
    log = view.panel.events.log.content
    assert "USBL noise σ = 1.5 m" in log
    assert "current = 0.40 m/s towards 326°" in log
    assert "sensors.sigma_xyz" not in log and "current.v_n" not in log


def test_the_event_log_says_what_it_leaves_out(view: SessionView, clock: VirtualClock) -> None:
    for i in range(EVENTS_KEPT + 100):
        view.session._log("retask", f"event {i}")
    clock.run(view, 0.5)
    log = view.panel.events.log.content
    assert f"event {EVENTS_KEPT + 99}" in log and f"event {EVENTS_KEPT - 1}" not in log
    assert f"{EVENTS_KEPT - EVENTS_SHOWN} earlier events: in the download below." in log
    assert f"100 events before those are not kept (the latest {EVENTS_KEPT} are)." in log
    view.panel.run_group.value = "Restart"  # a new run's log leaves nothing out
    clock.run(view, 0.5)
    assert "not kept" not in view.panel.events.log.content


def test_the_slower_parts_are_drawn_on_scene_frames_at_their_own_rates() -> None:
    periods = {"scene": 1 / 30, "slow": 1 / 5, "history": 1 / 2, "plots": 1 / 6, "status": 1 / 4}
    rates = view_module.Rates(periods, now=0.0, phase=0.37)
    runs: Counter[str] = Counter()
    frames = 0
    for k in range(1, 1001):  # 10 s of 10 ms ticks
        due = rates.take_due(k * 0.01)
        runs.update(due)
        frames += bool(due)
        assert not due or "scene" in due  # nothing between two scene frames
    assert frames == runs["scene"]
    for name, period in periods.items():  # every part keeps its rate
        assert abs(runs[name] - 10 / period) <= 1, (name, runs[name])

"""`auv-sim run --html` and the console's "Download replay (HTML)": run.html replays the
run's 3D scene from file://, offline."""

import io
import re

import numpy as np
import pytest
from browser import TEST_CANVAS_SCALE, launch_chromium, skip_unless_chromium
from console_testing import offline_view, wait_until
from PIL import Image
from test_console_panels import StandInViewer, ticking

import console.export
from console.camera import CAMERAS
from console.session import Pause, SetSpeed
from console.view import Audience
from sim.cli import main

pytestmark = [pytest.mark.browser, pytest.mark.slow, skip_unless_chromium]


@pytest.fixture(scope="module", params=["auv-sim run --html", "console download"])
def page_file(request, tmp_path_factory):
    """(run.html, its last sim time): written by the CLI, or sent by the console's Data
    tab download (the export thread, as a browser receives it)."""
    out = tmp_path_factory.mktemp("html")
    if request.param == "console download":
        return _console_download(out / "run.html")
    args = ["run", "--duration", "10", "--out", str(out), "--no-report", "--no-mcap", "--html"]
    assert main(args) == 0
    return out / "run.html", 9.9


def _console_download(path):
    with offline_view() as view, pytest.MonkeyPatch.context() as patch:
        patch.setattr(console.export, "backlog_bytes", lambda client: 0)  # no socket here
        viewer = StandInViewer()
        view.audience = Audience(lambda: [viewer], view.audience.atomic)
        view.camera = CAMERAS["Free"]  # the stand-in viewer has no camera
        view.session.submit(SetSpeed(10.0))
        with ticking(view):
            assert wait_until(lambda: view.session.state.t > 10.0)
            view.session.submit(Pause())
            assert wait_until(lambda: view.session.paused)
            view.download("html", viewer)
            assert wait_until(lambda: viewer.files, timeout_s=120)
    ((name, content),) = viewer.files.items()
    assert name.endswith("-run.html")
    path.write_bytes(content)
    return path, float(view.session.log.column("t")[-1])


def test_the_page_is_one_self_contained_file(page_file):
    text = page_file[0].read_text()
    assert "window.__VISER_EMBED_DATA__=" in text
    assert not re.search(r"""<(script|link|img)[^>]+(src|href)=["']?(https?:)?//""", text)
    assert re.findall(r"<title>(.*?)</title>", text)[0].endswith("AUV–diver run replay")
    assert "darkMode:true" in text  # the console's dark theme, its playback bar included


def test_the_page_replays_the_scene_from_file_with_a_timeline(page_file):
    path, last_t = page_file
    outside: list[str] = []
    with launch_chromium() as browser:
        page = browser.new_page(viewport={"width": 1280, "height": 800})
        page.set_default_timeout(120_000)  # a loaded 2-core machine renders slowly

        def offline(route):
            if not route.request.url.startswith(("file:", "data:", "blob:")):
                outside.append(route.request.url)
                return route.abort()
            return route.continue_()

        page.route("**/*", offline)
        with page.expect_console_message(lambda m: "Embedded data loaded" in m.text):
            page.goto(f"{path.as_uri()}?fixedDpr={TEST_CANVAS_SCALE}")
        clock = page.locator("input.mantine-NumberInput-input")
        slider = page.locator(".mantine-Slider-root [role=slider]")
        assert float(slider.get_attribute("aria-valuemax")) == pytest.approx(last_t, abs=0.1)
        start = float(clock.input_value())
        value = "parseFloat(document.querySelector('input.mantine-NumberInput-input').value)"
        page.wait_for_function(f"() => {value} > {start + 1}")  # playing: the clock moves on
        page.locator("button:has(.tabler-icon-player-pause-filled)").click()
        page.locator(".tabler-icon-player-play-filled").wait_for()
        paused_at = clock.input_value()
        page.wait_for_timeout(1500)
        assert clock.input_value() == paused_at  # paused
        clock.fill("7")  # seek
        page.wait_for_timeout(1000)
        assert float(slider.get_attribute("aria-valuenow")) == pytest.approx(7.0, abs=0.05)
        canvas = page.locator("canvas").last.screenshot()
    pixels = np.asarray(Image.open(io.BytesIO(canvas)).convert("RGB")).reshape(-1, 3).astype(int)
    r, g, b = pixels.T
    yellow = (r > 150) & (g > 130) & (b < 100)  # through the water's fog
    assert yellow.sum() > 300  # the circle at r_safe (yellow) is drawn
    assert len(np.unique(pixels // 16, axis=0)) > 50  # a scene, not one colour
    assert outside == []


@pytest.mark.parametrize("v0_n", [(0.3, 0.3, 0.0), (-0.4, 0.1, 0.0)])
def test_the_pages_camera_keeps_the_whole_run_in_view(v0_n):
    """The page cannot follow the pair (viser records no camera): from its camera, every
    logged AUV and diver position and the site lie within viser's 75-degree view, for a
    diver swimming away fast (the console's own start view lost them after minutes)."""
    from console.html_replay import camera_over_run
    from sim.config import preset, with_changes
    from sim.recording import RunRecord
    from sim.runner import run

    params = with_changes(preset("paper").params, {"duration": 120.0, "diver.v0_n": v0_n})
    log = run(params)
    position, look_at = camera_over_run(RunRecord(log, params, "paper"))
    axis = (look_at - position) / np.linalg.norm(look_at - position)
    tracks = [np.column_stack([log.column(f"{who}{a}") for a in "xyz"]) for who in ("", "diver_")]
    points = np.vstack([*tracks, np.asarray(params.guidance.site_n)])
    rays = points - position
    angles = np.degrees(np.arccos(rays @ axis / np.linalg.norm(rays, axis=1)))
    assert angles.max() < 0.45 * 75.0


def test_the_page_shows_the_runs_own_clock(tmp_path):
    """The page's timeline starts at its first frame (the console sends its last 10
    minutes): a label by the AUV gives the run's time, once a second."""
    import viser

    from console.html_replay import _record_frames
    from console.scene import SceneView
    from sim.config import preset, with_changes
    from sim.recording import RunRecord
    from sim.runner import run

    params = with_changes(preset("paper").params, {"duration": 3.0})
    log = run(params)
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    shown: list[str] = []

    class Clock:  # a label that keeps every text it was given
        text = property(lambda self: "", lambda self, text: shown.append(text))

    clock = Clock()
    try:
        scene = SceneView(server.scene, lambda _: None, params)
        _record_frames(scene, clock, server.get_scene_serializer(), RunRecord(log, params, "p"))
    finally:
        server.stop()
    assert shown == ["t = 0 s", "t = 1 s", "t = 2 s"]


def test_each_frame_draws_the_sensors_its_row_was_run_with() -> None:
    """A run that switches to the camera at t = 1 s: the page shows the frustum from then
    on only (it was drawn with the run's last settings throughout)."""
    import viser

    from console.html_replay import _record_frames
    from console.scene import SceneView
    from sim.config import preset, with_changes
    from sim.recording import RunRecord
    from sim.runner import run

    usbl = with_changes(preset("paper").params, {"duration": 3.0})
    camera = with_changes(usbl, {"sensors.localisation": "visual"})
    log = run(usbl)
    record = RunRecord(log, camera, "p", param_changes=((0.0, usbl), (1.0, camera)))
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    seen: list[tuple[float, bool]] = []
    try:
        scene = SceneView(server.scene, lambda _: None, camera)
        update_fast = scene.update_fast

        def drawn(moment) -> None:
            update_fast(moment)
            seen.append((moment.t, scene.frustum.visible))

        scene.update_fast = drawn
        clock = server.scene.add_label("/clock", "")
        _record_frames(scene, clock, server.get_scene_serializer(), record)
    finally:
        server.stop()
    assert seen and all(visible == (t > 1.0) for t, visible in seen), seen

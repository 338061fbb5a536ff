"""A real browser: headless Debian chromium (Playwright) loads the console, shows the 3D
canvas and the panels, and a gesture click and a slider move reach the server-side sim."""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from browser import launch_chromium, open_viser_page, skip_unless_chromium
from console_testing import console_server, wait_until
from playwright.sync_api import Browser, Page

from console.camera import CLOSE_UP_M, initial_camera
from console.server import TITLE, ConsoleServer
from console.session import Session
from sim.params import PositionMode

pytestmark = [pytest.mark.browser, skip_unless_chromium]
READY = "Position · R1 / R2"  # the first folder of the Mission tab
ARTIFACTS = Path(__file__).resolve().parent.parent / "artifacts"


@pytest.fixture(scope="module")
def browser() -> Iterator[Browser]:
    with launch_chromium() as b:
        yield b


@pytest.fixture
def server() -> Iterator[ConsoleServer]:
    with console_server() as s:
        yield s


def the_session(server: ConsoleServer) -> Session:
    assert wait_until(lambda: len(server.sessions()) == 1)
    return next(iter(server.sessions().values()))


def slider_thumb(page: Page, label: str):
    """The slider next to a GUI label."""
    row = page.get_by_text(label, exact=True).locator(
        "xpath=ancestor::div[.//*[@role='slider']][1]"
    )
    return row.get_by_role("slider").first


def test_browser_drives_the_sim(browser: Browser, server: ConsoleServer) -> None:
    page = open_viser_page(browser, server.url, ready_text=READY, timeout_s=60, canvas_scale=None)
    try:
        session = the_session(server)
        canvas = page.locator("canvas").first
        box = canvas.bounding_box()
        assert box is not None and box["width"] > 300 and box["height"] > 300
        assert page.title() == TITLE  # not viser's "Viser"
        for text in ("Telemetry", "Range to diver [m]", "R1 · following the diver", "RUNNING"):
            assert page.get_by_text(text).first.is_visible()
        assert wait_until(lambda: session.outputs is not None)
        start = session.outputs.eta[:3].copy()

        pause = page.get_by_role("button", name="Pause")
        top = pause.bounding_box()["y"]
        page.get_by_role("button", name="Stay here · R2").click()
        assert wait_until(lambda: session.state.guidance.position_mode is PositionMode.HOLD)
        page.get_by_text("R2 · holding position").first.wait_for(state="visible")
        page.get_by_role("button", name="Look at me · R3").click()  # a one-line heading
        page.get_by_text("R3 · face the diver").first.wait_for(state="visible")
        assert pause.bounding_box()["y"] == top  # the buttons stay put as the status changes

        page.get_by_role("tab", name="Tuning").click()
        k_p = session.params.gains.k_p
        thumb = slider_thumb(page, "k_p [1/s]")
        thumb.focus()
        for _ in range(5):
            thumb.press("ArrowRight")
        assert wait_until(lambda: session.params.gains.k_p == pytest.approx(k_p + 0.05))
        row = page.get_by_text("k_p [1/s]", exact=True).locator(
            "xpath=ancestor::div[.//*[@role='slider']][1]"
        )
        field = row.locator("input:not([type='hidden'])").last
        field.fill("50")  # typed out of range: clamped, shown as used, and told
        field.press("Enter")
        page.get_by_text("k_p [1/s]: 50 is outside 0.01 to 5; 5 is used.").wait_for()
        assert session.params.gains.k_p == 5.0 and field.input_value() == "5"

        assert wait_until(lambda: session.state.t > 3.0)
        moved = np.linalg.norm(session.outputs.eta[:3] - start)
        assert moved > 0.2, f"the AUV moved only {moved:.3f} m"
        page.get_by_role("tab", name="Mission").click()
        time.sleep(1.0)  # let the plots and the scene catch up for the picture
        ARTIFACTS.mkdir(exist_ok=True)
        page.screenshot(path=str(ARTIFACTS / "console_browser.png"))
        assert page.get_by_text("thrust demand").first.is_visible()
        scene = canvas.screenshot()  # an empty or one-colour WebGL canvas compresses to a few kB
        assert len(scene) > 40_000, f"the 3D canvas looks empty ({len(scene)} bytes of PNG)"
        page.get_by_role("tab", name="Events").click()
        page.get_by_text("gesture ‘stay’").first.wait_for(state="visible")
        page.get_by_text("k_p = 5").first.wait_for(state="visible")  # named as in the UI
        page.get_by_role("tab", name="Help").click()
        page.get_by_text("Cooperation modes").first.wait_for(state="visible")
    finally:
        page.close()


def test_the_camera_follows_the_pair_then_the_auv(browser: Browser, server: ConsoleServer) -> None:
    """Every tab starts on the initial view (not viser's default close-up), and the
    browser's own camera (as it reports it back) stays centred on the chosen target."""
    pages = [open_viser_page(browser, server.url, ready_text=READY, timeout_s=60) for _ in range(2)]
    try:
        assert wait_until(lambda: len(server.sessions()) == 2)
        position, look_at = initial_camera(server.options.scenario)
        expected = np.linalg.norm(position - look_at)

        def at_the_initial_distance(camera) -> bool:
            distance = np.linalg.norm(camera.position - camera.look_at)
            return abs(distance - expected) < 0.05 * expected

        for client in server.viser.get_clients().values():
            assert wait_until(lambda c=client: at_the_initial_distance(c.camera)), client.client_id
        page, (client, *_) = pages[0], server.viser.get_clients().values()
        pages.pop().close()  # the follow views need one tab: a second one drawing slows it
        session = server.sessions()[client.client_id]
        page.get_by_role("button", name="5", exact=True).click()

        def centred_on(target: np.ndarray) -> bool:
            return bool(np.linalg.norm(client.camera.look_at - target) < 0.3)

        assert wait_until(lambda: session.state.t > 10.0)
        assert wait_until(
            lambda: centred_on(0.5 * (session.outputs.diver_p + session.outputs.eta[:3]))
        )
        page.get_by_role("combobox", name="Camera").click()
        page.get_by_role("option", name="Follow AUV").click()
        assert wait_until(lambda: centred_on(session.outputs.eta[:3]))
        assert not centred_on(session.outputs.diver_p)
        distance = np.linalg.norm(client.camera.position - client.camera.look_at)
        assert distance == pytest.approx(CLOSE_UP_M, rel=0.05)  # zoomed in on the AUV
    finally:
        for page in pages:
            page.close()


@pytest.mark.slow
def test_browser_evaluates_the_gains_over_seeds(browser: Browser, server: ConsoleServer) -> None:
    """Tuning tab: fewest seeds, shortest duration, Evaluate; the progress, then the table and
    the figure of both gain sets appear in the page."""
    page = open_viser_page(browser, server.url, ready_text=READY, timeout_s=60)
    try:
        session = the_session(server)
        page.get_by_role("tab", name="Tuning").click()
        for label in ("Seeds", "Duration [s]"):
            thumb = slider_thumb(page, label)
            thumb.focus()
            thumb.press("Home")
        evaluate = page.get_by_role("button", name="Evaluate over 5 seeds")
        evaluate.wait_for(state="visible")
        assert wait_until(lambda: session.params.gains.k_p is not None)
        evaluate.click()
        page.get_by_text("Done", exact=True).first.wait_for(state="visible", timeout=60_000)
        figure = page.get_by_role("img", name="distribution of the range max error")
        figure.wait_for(state="visible")
        assert figure.evaluate("img => img.naturalWidth") > 300
        for text in ("session", "defaults", "median", "Range max error after convergence [m]"):
            assert page.get_by_text(text, exact=True).first.is_visible(), text
        assert (
            "5 seeds × 10 s"
            in page.get_by_text("Done", exact=True).first.locator("xpath=..").inner_text()
        )
        figure.scroll_into_view_if_needed()
        ARTIFACTS.mkdir(exist_ok=True)
        page.screenshot(path=str(ARTIFACTS / "console_evaluation_browser.png"))
    finally:
        page.close()

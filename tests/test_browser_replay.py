"""The Replay tab in a real browser: scrubbing the session pauses the live simulation and
says so, Back to live runs it again; Open recording replays an uploaded run.mcap (over the
server's 1 MiB message cap: viser sends it in parts) and answers a garbage file."""

from __future__ import annotations

import contextlib
import re
from collections.abc import Iterator
from pathlib import Path

import pytest
from browser import open_viser_page, skip_unless_chromium
from console_testing import wait_until
from playwright.sync_api import Locator, Page
from playwright.sync_api import TimeoutError as PlaywrightTimeout
from test_browser_console import ARTIFACTS, READY, browser, server, slider_thumb, the_session

from console.server import ConsoleServer
from sim.config import preset, with_changes
from sim.recording import RunRecord, mcap_bytes
from sim.runner import run

pytestmark = [pytest.mark.browser, pytest.mark.slow, skip_unless_chromium]
__all__ = ["browser", "server"]  # the fixtures, shared with test_browser_console
RECORDING_S = 100.0  # long enough for a run.mcap over 1 MiB


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Iterator[Path]:
    """A run.mcap as `auv-sim run` writes it, with its USBL fixes."""
    params = with_changes(preset("paper").params, {"duration": RECORDING_S})
    fixes = []
    log = run(params, observe=lambda o: o.new_fix is None or fixes.append((o.t, o.new_fix)))
    path = tmp_path_factory.mktemp("recording") / "run.mcap"
    path.write_bytes(mcap_bytes(RunRecord(log, params, "paper", fixes)))
    assert path.stat().st_size > 2**20
    yield path


def status_text(page: Page) -> str:
    return page.get_by_text("thrust demand").first.locator("xpath=ancestor::div[3]").inner_text()


def press(page: Page, thumb: Locator, key: str, shows: str) -> None:
    """Press `key` on the slider until the status `shows` it: on a loaded machine a press
    can reach the thumb while the slider re-renders (its end moves on 4 times a second)."""
    for _ in range(4):
        thumb.focus()
        thumb.press(key)
        with contextlib.suppress(PlaywrightTimeout):
            page.get_by_text(re.compile(shows)).wait_for(timeout=15_000)
            return
    raise AssertionError(f"{key} on the slider never showed {shows!r}")


def upload(page: Page, path: Path) -> None:
    with page.expect_file_chooser() as chooser:
        page.get_by_role("button", name="Open recording").click()
    chooser.value.set_files(str(path))


def test_scrubbing_pauses_live_and_back_to_live_runs_it_again(
    browser, server: ConsoleServer
) -> None:
    page = _open(browser, server)
    try:
        session = the_session(server)
        assert wait_until(lambda: session.state.t > 3.0)
        page.get_by_role("tab", name="Replay").click()
        thumb = slider_thumb(page, "t [s]")
        press(page, thumb, "Home", r"REPLAY t = 0\.0 s · live paused at")  # the session's start
        assert wait_until(lambda: session.paused)
        held = session.state.t
        page.wait_for_timeout(1000)
        assert session.state.t == held  # the live simulation does not advance
        page.get_by_role("button", name="step ▶").click()
        page.get_by_text(re.compile(r"REPLAY t = 0\.1 s")).wait_for()
        end = float(session.log.column("t")[-1])  # paused: the log holds still
        press(page, thumb, "End", rf"REPLAY t = {end:.1f} s")
        for _ in range(20):  # 2 s before the end: the plots hold a stretch of the run
            thumb.press("ArrowLeft")
        page.mouse.move(600, 700)  # no tooltip over the tab in the picture
        page.wait_for_timeout(1000)
        ARTIFACTS.mkdir(exist_ok=True)
        page.screenshot(path=str(ARTIFACTS / "console_replay_browser.png"))
        page.get_by_role("button", name="Back to live").click()
        page.get_by_text(re.compile("REPLAY t =")).wait_for(state="hidden")
        assert wait_until(lambda: not session.paused and session.state.t > held + 0.5)
    finally:
        page.close()


def test_open_recording_replays_a_run_mcap_and_refuses_garbage(
    browser, server: ConsoleServer, recording: Path, tmp_path: Path
) -> None:
    page = _open(browser, server)
    try:
        session = the_session(server)
        page.get_by_role("tab", name="Replay").click()
        upload(page, recording)
        page.get_by_text(re.compile(r"Opened run\.mcap: 1000 rows, t = 0\.0-99\.9 s")).wait_for()
        page.get_by_text(re.compile(r"REPLAY of run\.mcap t = 0\.0 s · live paused")).wait_for()
        assert wait_until(lambda: session.paused)
        page.get_by_role("button", name="Play").click()
        page.get_by_text(re.compile(r"REPLAY of run\.mcap t = [1-9]")).wait_for()
        garbage = tmp_path / "notes.mcap"
        garbage.write_bytes(b"not a recording\n" * 100)
        upload(page, garbage)
        page.get_by_text(re.compile(r"notes\.mcap is neither an MCAP recording")).wait_for()
        assert "REPLAY of run.mcap" in status_text(page)  # the replay shown is unchanged
    finally:
        page.close()


def _open(browser, server: ConsoleServer) -> Page:
    return open_viser_page(browser, server.url, ready_text=READY, timeout_s=60)

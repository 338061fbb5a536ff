"""Helpers for browser tests: Debian chromium driven by Playwright, and viser pages.

Playwright only drives the system chromium (``executable_path``); never run
``playwright install``. Playwright's ``launch()`` gives each browser a fresh temporary
profile (``--user-data-dir``) and deletes it on close.

Usage in a test module (sync API: not inside a running asyncio loop)::

    import pytest
    from browser import launch_chromium, open_viser_page, skip_unless_chromium

    pytestmark = [pytest.mark.browser, skip_unless_chromium]

    @pytest.fixture(scope="module")
    def browser():
        with launch_chromium() as b:
            yield b

    def test_page(browser, console_url):
        page = open_viser_page(browser, console_url, ready_text="Mission")
        page.screenshot(path="out/console.png")
"""

from __future__ import annotations

import contextlib
import shutil
from collections.abc import Iterator
from pathlib import Path

import pytest
from playwright.sync_api import Browser, Page, sync_playwright
from playwright.sync_api import TimeoutError as PlaywrightTimeout

CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--disable-background-networking",
    "--disable-component-update",
    "--no-first-run",
    "--disable-quic",
    "--disable-sync",
]
VIEWPORT = {"width": 1280, "height": 800}
TEST_CANVAS_SCALE = 0.5
# Shown by viser's panel header whenever the websocket is up, even with a custom panel label.
CONNECTED_ICON = ".tabler-icon-cloud-check"
WEBGL_TOAST = "#webgl-software-rendering"


def chromium_path() -> str | None:
    """The system chromium executable, or None if it is not installed."""
    found = shutil.which("chromium")
    if found is not None:
        return found
    fallback = Path("/usr/bin/chromium")
    return str(fallback) if fallback.exists() else None


skip_unless_chromium = pytest.mark.skipif(
    chromium_path() is None, reason="chromium not installed (apt-get install chromium)"
)


@contextlib.contextmanager
def launch_chromium(args: list[str] | None = None) -> Iterator[Browser]:
    """Start headless system chromium with SwiftShader WebGL; close it on exit."""
    executable = chromium_path()
    if executable is None:
        raise RuntimeError("chromium not found: apt-get install -y chromium")
    with sync_playwright() as playwright:
        browser = playwright.chromium.launch(
            executable_path=executable, headless=True, args=CHROMIUM_ARGS + (args or [])
        )
        try:
            yield browser
        finally:
            browser.close()


def open_viser_page(
    browser: Browser,
    url: str,
    *,
    ready_text: str | None = None,
    timeout_s: float = 30.0,
    canvas_scale: float | None = TEST_CANVAS_SCALE,
) -> Page:
    """Open a viser page and return it once connected, GUI shown and the WebGL toast closed.

    ``ready_text``, if given, is a GUI text to wait for as well (e.g. a folder title).
    ``canvas_scale`` is the 3D canvas's pixels per CSS pixel (viser's ``fixedDpr``), None
    for viser's own (adaptive, 0.75-1 here): software WebGL costs per pixel drawn, and at
    0.5 a page takes a quarter less CPU (bench: tests/test_browser_console.py alone). The
    page's layout and every DOM element are unchanged; the test that keeps the console's
    picture and checks its canvas is not empty passes None.
    """
    timeout_ms = timeout_s * 1000
    page = browser.new_page(viewport=VIEWPORT)
    page.set_default_timeout(timeout_ms)
    if canvas_scale is not None:
        url += ("&" if "?" in url else "?") + f"fixedDpr={canvas_scale:g}"
    page.goto(url, wait_until="domcontentloaded")
    page.locator("canvas").first.wait_for(state="attached")
    page.locator(CONNECTED_ICON).first.wait_for(state="visible")
    page.get_by_text("Connecting...").first.wait_for(state="hidden")
    if ready_text is not None:
        page.get_by_text(ready_text).first.wait_for(state="visible")
    close_webgl_toast(page)
    return page


def close_webgl_toast(page: Page, appear_timeout_s: float = 2.0) -> None:
    """Close viser's "Software WebGL rendering detected" notification if it shows up."""
    toast = page.locator(WEBGL_TOAST)
    with contextlib.suppress(PlaywrightTimeout):
        toast.wait_for(state="visible", timeout=appear_timeout_s * 1000)
    if toast.count() == 0:
        return
    toast.locator(".mantine-Notification-closeButton").click()
    toast.wait_for(state="detached")

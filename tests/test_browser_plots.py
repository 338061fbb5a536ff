"""The telemetry plots in a real browser: every plot shown draws its axes (tick labels and
grid) from the start, not only once its y range first changes.

What the browser paints is read from each uPlot canvas (viser registers every inline chart
under ``window.__viserTestpoints.uplots``): the strips left of and below the plotting area
hold nothing but the axes' labels and ticks, so a strip with no painted pixel is an axis
that was never laid out.
"""

from __future__ import annotations

import time

import pytest
from browser import open_viser_page, skip_unless_chromium
from console_testing import wait_until
from playwright.sync_api import Browser, Page
from test_browser_console import browser, server

from console.server import ConsoleServer

pytestmark = [pytest.mark.browser, skip_unless_chromium]
__all__ = ["browser", "server"]  # the fixtures, shared with test_browser_console

# viser 1.1.1 mounts a uPlot at width 0 (before its container is measured); if a data push
# lands in the React commit of its first resize, uPlot 1.6.32's redraw() drops the axis
# layout setSize() queued, until a scale changes: console.plots.windowed makes the x scale
# change on every update. Without it this failed 4 of 4 runs here (Range, Diver estimate).
SETTLE_S = 5.0  # 30 plot updates at 6 Hz: any plot shown should have its axes by then

# For each inline chart: its title, width, and the painted (alpha > 0) pixels of the
# y axis strip (left of the plotting area) and of the x axis strip (below it).
AXIS_PIXELS = """() => Object.values(window.__viserTestpoints?.uplots ?? {}).map(({chart}) => {
  const u = chart, b = u.bbox, can = u.ctx.canvas;
  const painted = (x, y, w, h) => {
    if (w < 1 || h < 1) return 0;
    const px = u.ctx.getImageData(x, y, w, h).data;
    let n = 0;
    for (let i = 3; i < px.length; i += 4) if (px[i] > 0) n++;
    return n;
  };
  return {
    title: u.root.querySelector('.u-title')?.textContent ?? '',
    width: u.width,
    y_axis: painted(0, b.top, b.left, b.height),
    x_axis: painted(b.left, b.top + b.height, b.width, can.height - b.top - b.height),
  };
})"""


Y_LABELS = """() => Object.fromEntries(Object.values(window.__viserTestpoints?.uplots ?? {})
  .map(({chart}) => [chart.root.querySelector('.u-title')?.textContent ?? '',
                     (chart.axes[1]._values ?? []).filter((v) => v != null)]))"""


def axis_pixels(page: Page) -> list[dict]:
    return page.evaluate(AXIS_PIXELS)


def test_every_plot_shown_draws_its_axes_from_the_start(
    browser: Browser, server: ConsoleServer
) -> None:
    """The range to the diver keeps its y range for the first minute (from the start
    range down to r_safe), so a plot whose axes were not laid out when it got its width
    showed no ticks or grid for that minute."""
    page = open_viser_page(browser, server.url, ready_text="Range to diver [m]", timeout_s=60)
    try:
        assert wait_until(lambda: (p := axis_pixels(page)) and all(c["width"] > 0 for c in p))
        time.sleep(SETTLE_S)
        plots = axis_pixels(page)
        assert "Range to diver [m]" in [c["title"] for c in plots]
        bare = [c for c in plots if c["y_axis"] == 0 or c["x_axis"] == 0]
        assert not bare, f"plots drawn without axes: {bare}"
        labels = page.evaluate(Y_LABELS)  # what uPlot wrote beside its y ticks
        repeated = {title: v for title, v in labels.items() if len(set(v)) < len(v)}
        assert not repeated, f"y tick labels that repeat: {repeated}"
    finally:
        page.close()

"""How fast a browser without a GPU draws the console: frames per second and the delay of a
page action (a round trip to the page's main thread), in headless Debian chromium with
software WebGL (SwiftShader), as on a workshop laptop or a VM without a GPU.

    python bench/bench_client_fps.py [--rounds 2] [--seconds 4]

One console in this process, one tab at 1280x800 following the paper scenario live. Two
lightings, alternated `--rounds` times so that the machine's drift hits both: the
console's own (viser's default lights without shadows, no environment map) and the same
scene with an environment map and shadows (viser's richer look).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]

from browser import launch_chromium, open_viser_page  # noqa: E402
from console_testing import console_server  # noqa: E402

FRAMES_PER_S = """(seconds) => new Promise((done) => {
    let frames = 0;
    const start = performance.now();
    const frame = () => {
        frames++;
        if (performance.now() - start < seconds * 1000) requestAnimationFrame(frame);
        else done(frames / seconds);
    };
    requestAnimationFrame(frame);
})"""
SETTLE_S = 2.0  # after a lighting change, before measuring


def action_delay_ms(page, n: int = 9) -> float:
    """Median time of a trivial page.evaluate: how long a click waits for the page."""
    delays = []
    for _ in range(n):
        start = time.perf_counter()
        page.evaluate("0")
        delays.append((time.perf_counter() - start) * 1000)
    return statistics.median(delays)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--seconds", type=float, default=4.0)
    args = parser.parse_args()
    with launch_chromium() as browser, console_server() as server:
        page = open_viser_page(browser, server.url, ready_text="Position · R1 / R2", timeout_s=90)
        scene = server.viser.scene
        lightings = {
            "console (lights, no shadows)": lambda: (
                scene.configure_environment_map(None, environment_intensity=0.0),
                scene.configure_default_lights(True, cast_shadow=False),
            ),
            "environment map + shadows": lambda: (
                scene.configure_environment_map("warehouse"),
                scene.configure_default_lights(True, cast_shadow=True),
            ),
        }
        results: dict[str, list[tuple[float, float]]] = {name: [] for name in lightings}
        for _ in range(args.rounds):
            for name, apply in lightings.items():
                apply()
                time.sleep(SETTLE_S)
                fps = page.evaluate(FRAMES_PER_S, args.seconds)
                results[name].append((fps, action_delay_ms(page)))
    print(f"{'lighting':32s} {'frames/s':>9s} {'action delay':>13s}")
    for name, rows in results.items():
        fps = statistics.median(r[0] for r in rows)
        delay = statistics.median(r[1] for r in rows)
        print(f"{name:32s} {fps:9.1f} {delay:10.0f} ms")


if __name__ == "__main__":
    main()

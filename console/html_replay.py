"""A run as one self-contained HTML page that replays its 3D scene offline (from file://).

The console's own `SceneView` draws each moment of the log on a private viser server (on
loopback, never served to anyone); viser's scene serializer records the scene messages with
the sim time between frames, and `as_html` embeds the recording in viser's built client:
one page with the scene, a timeline, play/pause and the playback speed. viser records
scene messages only, so the page has no control panel or plots.
"""

from __future__ import annotations

import contextlib
import io
from pathlib import Path

import numpy as np
import viser

from console.assets import retitled
from console.camera import initial_camera
from console.replay import LoggedMoment, fixes_until, log_until
from console.scene import SceneView
from sim.config import Scenario
from sim.recording import RunRecord, scene_rows

SLOW_EVERY = 2  # frames (at 10 Hz) per redraw of the uncertainty and current: 5 Hz
HISTORY_EVERY = 10  # frames per redraw of the trails and fixes: 1 Hz


def html_text(record: RunRecord) -> str:
    """The page replaying `record`'s scene (viser's client with the recording embedded)."""
    with contextlib.redirect_stdout(io.StringIO()):  # viser's banner: this server is private
        server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        # SceneView lights it with viser's default lights only (no environment map, which
        # would not load from file:// and would wash every colour out).
        scene = SceneView(server.scene, lambda _: None, record.params)
        scene.show_handles(False)
        position, look_at = camera_over_run(record)
        server.initial_camera.up = (0.0, 0.0, -1.0)
        server.initial_camera.position = tuple(position)
        server.initial_camera.look_at = tuple(look_at)
        serializer = server.get_scene_serializer()
        # the page's timeline counts from its first frame: the run's own clock, just under
        # the AUV's label (which is anchored above the same point)
        clock = server.scene.add_label(
            "/auv/clock", "", position=(0.0, 1.0, -1.8), anchor="top-left",
            font_screen_scale=0.75,
        )  # fmt: skip
        with server.atomic():  # one wake-up of viser's loop, not one per frame (5 ms each)
            _record_frames(scene, clock, serializer, record)
        page = serializer.as_html(dark_mode=True)  # the console's theme: its playback bar too
        return retitled(page, f"{record.scenario_name} · AUV–diver run replay")
    finally:
        with contextlib.redirect_stdout(io.StringIO()):
            server.stop()


def camera_over_run(record: RunRecord) -> tuple[np.ndarray, np.ndarray]:
    """(position, look_at) that keep the whole run in view: the page's camera cannot follow
    (viser records the scene, not the camera). From the console's initial direction, at the
    centre of everything the AUV, the diver and the site cover, and at least as far back
    as that extent's diagonal (viser's 75-degree field of view then holds it)."""
    position, look_at = initial_camera(Scenario(record.scenario_name, "", record.params))
    log = record.log
    points = np.vstack((
        np.column_stack([log.column(name) for name in ("x", "y", "z")]),
        np.column_stack([log.column(name) for name in ("diver_x", "diver_y", "diver_z")]),
        np.asarray(record.params.guidance.site_n, float)[None, :],
    ))  # fmt: skip
    low, high = points.min(axis=0), points.max(axis=0)
    centre = 0.5 * (low + high)
    direction = position - look_at
    distance = max(float(np.linalg.norm(direction)), float(np.linalg.norm(high - low)))
    return centre + distance * direction / np.linalg.norm(direction), centre


def _record_frames(
    scene: SceneView,
    clock: viser.LabelHandle,
    serializer: viser.infra.StateSerializer,
    record: RunRecord,
) -> None:
    """Each logged moment drawn at 10 Hz, the sim time between them recorded as sleeps, the
    run's clock (`clock`) at 1 Hz."""
    log, rows = record.log, record.log.rows()
    fix_times = [t for t, _ in record.fixes]
    shown = scene_rows(log)
    last_t, shown_params = None, record.settings.of_rows(rows[shown, 0])
    for frame, (i, params) in enumerate(zip(shown.tolist(), shown_params, strict=True)):
        moment = LoggedMoment(rows[i], params)
        if last_t is not None:
            serializer.insert_sleep(moment.t - last_t)
        last_t = moment.t
        scene.update_fast(moment)
        if frame % SLOW_EVERY == 0:
            scene.update_slow(moment)
        if frame % HISTORY_EVERY == 0:
            fixes = fixes_until(record.fixes, fix_times, moment.t)
            scene.update_history(log_until(log, i), fixes, moment.t)
            clock.text = f"t = {moment.t:.0f} s"


def write_html(path: Path, record: RunRecord) -> None:
    """Write the replay page to `path` (replaced if it exists: stage it, `sim.log.staged`)."""
    path.write_text(html_text(record), encoding="utf-8")

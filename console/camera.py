"""Camera geometry: the initial view, the camera choices and following a target.

Every choice but "Free" keeps a point at the centre of the view; the operator still orbits
and zooms around it. Choosing one also puts the camera at that choice's own distance
(and, for the top-down view, straight above), so each starts where it shows its subject.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import viser
from viser._messages import SetCameraLookAtMessage, SetCameraPositionMessage

from sim.config import Scenario
from sim.guidance import path_axes
from sim.loop import Outputs
from sim.params import SimParams

UP = np.array([0.0, 0.0, -1.0])  # NED: the viewer's up is -z
FOLLOW_DEAD_BAND_M = 0.05  # a followed camera lags its target by at most this
CLOSE_UP_M = 9.0  # "Follow AUV": the vehicle (about 1 m drawn) fills a tenth of the view
TOP_DOWN_TILT = 0.02  # a straight-down view has no "up" for the orbit controls
OBLIQUE_ELEVATION = 35.0  # degrees above the horizon a chosen view is brought to


@dataclass(frozen=True)
class CameraChoice:
    name: str
    centre: Callable[[Outputs], np.ndarray] | None  # None: the operator moves it
    distance: Callable[[Outputs], float] | None = None  # set on choosing; None keeps it
    top_down: bool = False


def _both(o: Outputs) -> np.ndarray:
    return 0.5 * (o.eta[:3] + o.diver_p)


def _path_span(params: SimParams) -> float:
    """The widest the path around the diver is: 2 r_safe, or twice the ellipse's longer axis."""
    return 2.0 * max(path_axes(params.guidance))


def _framing(o: Outputs) -> float:
    """A distance that shows the diver, the AUV and the path around the diver."""
    spread = np.linalg.norm(o.eta[:3] - o.diver_p) + _path_span(o.params)
    return float(np.clip(1.3 * spread, 12.0, 60.0))


def _scene(o: Outputs) -> np.ndarray:
    """The middle of the diver, the AUV and the mission site (the paper's Fig. 6)."""
    return (o.eta[:3] + o.diver_p + np.asarray(o.params.guidance.site_n)) / 3.0


def _scene_framing(o: Outputs) -> float:
    site = np.asarray(o.params.guidance.site_n)
    points = np.stack((o.eta[:3], o.diver_p, site))
    spread = float(np.max(np.linalg.norm(points[:, :2] - _scene(o)[:2], axis=1)))
    return float(np.clip(2.6 * spread + _path_span(o.params), 15.0, 120.0))


CAMERA_CHOICES = (
    CameraChoice("Diver and AUV", _both, _framing),
    CameraChoice("Follow AUV", lambda o: o.eta[:3], lambda o: CLOSE_UP_M),
    CameraChoice("Follow diver", lambda o: o.diver_p, _framing),
    CameraChoice("Top-down (Fig. 6)", _scene, _scene_framing, top_down=True),
    CameraChoice("Free", None),
)
CAMERAS = {choice.name: choice for choice in CAMERA_CHOICES}
CAMERA_NAMES = tuple(CAMERAS)


def initial_camera(scenario: Scenario) -> tuple[np.ndarray, np.ndarray]:
    """(position, look_at): centred between the diver and the AUV (what the default camera
    follows), from above and to the side of the diver-AUV line, close enough that the AUV
    reads at once, far enough back to see the circle around the diver."""
    p = scenario.params
    diver = np.array(p.diver.p0_n, float)
    auv = np.array(p.initial.eta0[:3], float)
    to_auv = auv - diver
    centre = 0.5 * (diver + auv)
    separation = float(np.linalg.norm(to_auv))
    distance = float(np.clip(0.9 * separation + _path_span(p), 12.0, 40.0))
    along = to_auv / max(separation, 1e-9)
    side = np.array([-to_auv[1], to_auv[0], 0.0])
    side = side / np.linalg.norm(side) if np.linalg.norm(side) > 1e-6 else np.array([0, 1.0, 0])
    offset = side - 0.3 * along + 0.7 * UP
    return centre + distance * offset / np.linalg.norm(offset), centre


def aim_camera(camera: viser.CameraHandle, scenario: Scenario) -> None:
    """Put a viewer's camera on the initial view."""
    position, look_at = initial_camera(scenario)
    place(camera, position, look_at)


def place(camera: viser.CameraHandle, position: np.ndarray, look_at: np.ndarray) -> None:
    camera.up_direction = tuple(UP)
    camera.position = position
    camera.look_at = look_at  # after the position, which moves the look-at point too


def frame(camera: viser.CameraHandle, choice: CameraChoice, o: Outputs) -> None:
    """Put the camera where `choice` starts: its centre at its distance, along the
    camera's present direction (or from straight above)."""
    if choice.centre is None:
        return
    centre = choice.centre(o)
    direction = np.asarray(camera.position) - np.asarray(camera.look_at)
    if choice.distance is not None:
        distance = choice.distance(o)
    else:  # keep the present distance
        distance = float(np.linalg.norm(direction))
    if choice.top_down:
        north = np.array([-TOP_DOWN_TILT, 0.0, 0.0])  # seen from just south: north is up
        direction = UP + north
    else:
        direction = _oblique(direction)
    place(camera, centre + distance * direction, centre)


def _oblique(direction: np.ndarray) -> np.ndarray:
    """The unit direction from the centre to the camera, kept where it looks obliquely down,
    else brought to OBLIQUE_ELEVATION round the same bearing: from below or level the
    scene is edge-on, and from straight above (after "Top-down") its depth is lost."""
    direction = direction / max(float(np.linalg.norm(direction)), 1e-9)
    elevation = math.degrees(math.asin(float(np.clip(-direction[2], -1.0, 1.0))))
    if 5.0 < elevation < 70.0:
        return direction
    horizontal = direction[:2] if np.hypot(*direction[:2]) > 1e-6 else np.array([-1.0, 0.0])
    horizontal = horizontal / np.hypot(*horizontal)  # its bearing; from the south if none
    angle = math.radians(OBLIQUE_ELEVATION)
    return np.array([*(math.cos(angle) * horizontal), 0.0]) + math.sin(angle) * UP


def framed(camera: viser.CameraHandle, choice: CameraChoice, o: Outputs) -> bool:
    """Whether the camera is at `choice`'s distance (within 5 %) from its centre."""
    if choice.centre is None or choice.distance is None:
        return True
    distance = float(np.linalg.norm(np.asarray(camera.position) - choice.centre(o)))
    return abs(distance - choice.distance(o)) < 0.05 * choice.distance(o)


def follow(camera: viser.CameraHandle, target: np.ndarray) -> None:
    """Re-centre the camera on `target` once it is off by more than a dead band: a camera
    move costs the server about as much as the rest of a scene frame, and the browser
    answers each with a camera report, so a target moving at 0.1-1 m/s needs it a few
    times a second rather than at the full scene rate."""
    offset = target - camera.look_at
    if offset @ offset > FOLLOW_DEAD_BAND_M**2:
        translate(camera, offset)


def translate(camera: viser.CameraHandle, offset: np.ndarray) -> None:
    """Move the camera and its look-at point by `offset`, as viser's position setter does,
    but without solving for the orientation twice (its setters' 0.55 ms a call): a
    translation keeps the orientation."""
    state = camera._state
    state.position = state.position + offset
    state.look_at = state.look_at + offset
    state.update_timestamp = time.time()
    send = state.client._websock_connection.queue_message
    send(SetCameraPositionMessage((*map(float, state.position),)))
    send(SetCameraLookAtMessage((*map(float, state.look_at),)))


def at_viser_default(camera: viser.CameraHandle) -> bool:
    """Whether a browser reports viser's built-in start position, (3, 3, 3) up to signs. A
    loaded browser can apply it (with or without its look-at point) after the server aimed
    the camera; a followed camera would then keep that close-up. No operator lands exactly
    on it."""
    # np.allclose's tolerance in floats: np.allclose took 25 us a viewer a scene frame
    return all(abs(abs(float(c)) - 3.0) <= 3e-5 for c in camera.position)

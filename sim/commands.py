"""Typed operator and diver commands that `sim.loop.step` applies between two steps.

Diver gestures (paper Section III, strategy iv: retask the robot on-line) map onto the
cooperation modes R1-R3:

| gesture        | effect                                  |
|----------------|-----------------------------------------|
| follow_me      | R1 FOLLOW                               |
| stay           | R2 HOLD where the vehicle is            |
| go_to_site     | R2 GO_TO the mission site               |
| look_at_me     | R3 FACE_DIVER                           |
| point_to_site  | R3 FACE_SITE                            |
| lead_the_way   | R3 ALONG_TRACK                          |
| ok             | R3 AUTO (the paper's heading schedule)  |

Parameter changes (gains, current, noise, radius, site) are not commands of the loop: the
caller validates a new `SimParams` with `sim.config` and passes it to the next step.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

from sim.params import HeadingMode, PositionMode, Vec3, Velocity3


class Gesture(StrEnum):
    FOLLOW_ME = "follow_me"
    STAY = "stay"
    GO_TO_SITE = "go_to_site"
    LOOK_AT_ME = "look_at_me"
    POINT_TO_SITE = "point_to_site"
    LEAD_THE_WAY = "lead_the_way"
    OK = "ok"


@dataclass(frozen=True)
class SetPositionMode:
    mode: PositionMode
    goal_n: Vec3 | None = None  # GO_TO point; None is the mission site


@dataclass(frozen=True)
class SetHeadingMode:
    mode: HeadingMode


@dataclass(frozen=True)
class DiverGesture:
    gesture: Gesture


@dataclass(frozen=True)
class MoveDiver:
    """Teleport the true diver (drag in the console); the tracker must find it again."""

    p_n: Vec3


@dataclass(frozen=True)
class SetDiverVelocity:
    v_n: Velocity3


Command = SetPositionMode | SetHeadingMode | DiverGesture | MoveDiver | SetDiverVelocity

GESTURE_COMMANDS: dict[Gesture, SetPositionMode | SetHeadingMode] = {
    Gesture.FOLLOW_ME: SetPositionMode(PositionMode.FOLLOW),
    Gesture.STAY: SetPositionMode(PositionMode.HOLD),
    Gesture.GO_TO_SITE: SetPositionMode(PositionMode.GO_TO),
    Gesture.LOOK_AT_ME: SetHeadingMode(HeadingMode.FACE_DIVER),
    Gesture.POINT_TO_SITE: SetHeadingMode(HeadingMode.FACE_SITE),
    Gesture.LEAD_THE_WAY: SetHeadingMode(HeadingMode.ALONG_TRACK),
    Gesture.OK: SetHeadingMode(HeadingMode.AUTO),
}

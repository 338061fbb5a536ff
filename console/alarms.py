"""Alarms: diver contact lost or re-acquired, too close, too far, thruster saturation,
numerical fault.

`active_conditions` reads one step's outputs against the thresholds in
`sim.params.GuidanceParams`; `AlarmMonitor` turns those conditions into raise and clear
events, holding each alarm for `clear_after_s` (3 s) of sim time so a flickering condition gives
one alarm, not a storm of notifications. Thruster saturation is raised only once the demand
has exceeded the limit for `RAISE_AFTER_S` continuously: a start-up transient is no alarm.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum
from typing import Protocol

from sim.guidance import path_axes
from sim.params import Localisation, SimParams


class Alarm(StrEnum):
    CONTACT_LOST = "diver contact lost"
    REACQUIRED = "diver re-acquired"
    TOO_CLOSE = "too close to the diver"
    TOO_FAR = "too far from the diver"
    SATURATION = "thruster saturation"
    FAULT = "numerical fault"


@dataclass(frozen=True)
class AlarmChange:
    alarm: Alarm
    raised: bool  # False: cleared
    t: float  # sim time, s
    detail: str


class Readings(Protocol):
    """What the alarms read from `sim.loop.Outputs`."""

    @property
    def range(self) -> float: ...  # m, AUV to the true diver

    @property
    def fix_age(self) -> float: ...  # s since the last accepted USBL fix

    @property
    def saturation(self) -> float: ...  # peak thruster demand / limit, > 1 saturated

    @property
    def reacquired_age(self) -> float: ...  # s since the tracker last re-acquired (inf: never)


# what a "fix" is, by the way the AUV locates the diver
FIX_NAMES = {
    Localisation.USBL: "USBL fix",
    Localisation.LBL: "LBL fix",
    Localisation.RANGE_ONLY: "modem range",
    Localisation.VISUAL: "camera sighting",
}
REACQUIRED_SHOWN_S = 2.0  # sim s a re-acquisition stays an active condition
RAISE_AFTER_S = {Alarm.SATURATION: 1.0}  # sim s a condition must hold before it is raised


def active_conditions(o: Readings | None, params: SimParams, fault: str | None) -> dict[Alarm, str]:
    """The alarm conditions true now, each with a human detail."""
    active: dict[Alarm, str] = {}
    if fault is not None:
        active[Alarm.FAULT] = fault
    if o is None:
        return active
    g = params.guidance
    if o.fix_age > g.alarm_contact_lost_s:
        fix = FIX_NAMES[params.sensors.localisation]
        active[Alarm.CONTACT_LOST] = f"no {fix} for {o.fix_age:.1f} s"
    if o.reacquired_age <= REACQUIRED_SHOWN_S:
        active[Alarm.REACQUIRED] = (
            f"the tracker restarted on a run of gated fixes {o.reacquired_age:.1f} s ago"
        )
    too_close, distance = g.r_safe - g.alarm_close_margin, o.range
    if distance < too_close:
        active[Alarm.TOO_CLOSE] = "range {} m < {} m".format(*_told_apart(distance, too_close))
    too_far = max(path_axes(g)) + g.alarm_far_m  # beyond the path's farthest point
    if distance > too_far:
        active[Alarm.TOO_FAR] = "range {} m > {} m".format(*_told_apart(distance, too_far))
    if o.saturation > 1.0:
        active[Alarm.SATURATION] = f"thrust demand {100 * o.saturation:.0f} % of the limit"
    return active


def _told_apart(a: float, b: float) -> tuple[str, str]:
    """a and b with 2 decimals, or as many more (up to 4) as it takes for them to differ:
    "range 2.996 m < 3.000 m", not "3.00 m < 3.00 m"."""
    for digits in (2, 3, 4):
        shown = f"{a:.{digits}f}", f"{b:.{digits}f}"
        if shown[0] != shown[1]:
            break
    return shown


class AlarmMonitor:
    """Raise an alarm once its condition has held for its `RAISE_AFTER_S` (others at once);
    clear it once the condition has been false for `clear_after_s` of sim time."""

    def __init__(self, clear_after_s: float = 3.0) -> None:
        self.clear_after_s = clear_after_s
        self.active: dict[Alarm, str] = {}
        self._last_true: dict[Alarm, float] = {}
        self._true_since: dict[Alarm, float] = {}  # start of each condition's current spell

    def update(self, t: float, conditions: dict[Alarm, str]) -> list[AlarmChange]:
        if not conditions and not self.active:  # most steps: nothing to raise or clear
            self._true_since = {}
            return []
        changes = []
        self._true_since = {a: self._true_since.get(a, t) for a in conditions}
        for alarm, detail in conditions.items():
            held = t - self._true_since[alarm]
            if alarm not in self.active and held < RAISE_AFTER_S.get(alarm, 0.0):
                continue
            self._last_true[alarm] = t
            if alarm not in self.active:
                changes.append(AlarmChange(alarm, True, t, detail))
            self.active[alarm] = detail
        for alarm in [a for a in self.active if a not in conditions]:
            if t - self._last_true[alarm] >= self.clear_after_s:
                changes.append(AlarmChange(alarm, False, t, self.active.pop(alarm)))
        return changes

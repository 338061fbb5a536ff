"""Alarm conditions against the thresholds in GuidanceParams, and raise/clear with hold."""

from __future__ import annotations

from dataclasses import dataclass, replace

from console.alarms import Alarm, AlarmMonitor, active_conditions
from sim.config import preset


@dataclass(frozen=True)
class Readings:
    """The three outputs the alarms read (sim.loop.Outputs derives them)."""

    range: float
    fix_age: float
    saturation: float


def test_each_condition_follows_its_threshold() -> None:
    params = preset("paper").params
    g = params.guidance
    nominal = Readings(range=g.r_safe, fix_age=0.0, saturation=0.5)
    assert active_conditions(nominal, params, None) == {}
    cases = {
        Alarm.CONTACT_LOST: replace(nominal, fix_age=g.alarm_contact_lost_s + 0.1),
        Alarm.TOO_CLOSE: replace(nominal, range=g.r_safe - g.alarm_close_margin - 0.1),
        Alarm.TOO_FAR: replace(nominal, range=g.r_safe + g.alarm_far_m + 0.1),
        Alarm.SATURATION: replace(nominal, saturation=1.2),
    }
    for alarm, o in cases.items():
        assert set(active_conditions(o, params, None)) == {alarm}
    assert set(active_conditions(None, params, "boom")) == {Alarm.FAULT}


def test_monitor_raises_at_once_and_clears_after_the_hold() -> None:
    monitor = AlarmMonitor(clear_after_s=1.0)
    raised = monitor.update(0.0, {Alarm.SATURATION: "110 %"})
    assert [(c.alarm, c.raised) for c in raised] == [(Alarm.SATURATION, True)]
    assert monitor.update(0.1, {Alarm.SATURATION: "120 %"}) == []  # no storm
    assert monitor.update(0.5, {}) == []  # flicker off: still held
    assert monitor.active == {Alarm.SATURATION: "120 %"}
    cleared = monitor.update(1.2, {})
    assert [(c.alarm, c.raised, c.t) for c in cleared] == [(Alarm.SATURATION, False, 1.2)]
    assert monitor.active == {}

"""Alarm conditions against the thresholds in GuidanceParams, and raise/clear with hold."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from console.alarms import Alarm, AlarmMonitor, active_conditions
from console.session import Session
from console.status import ALARM_RED, WARN_AMBER, render_status
from sim.config import preset, with_changes


@dataclass(frozen=True)
class Readings:
    """The outputs the alarms read (sim.loop.Outputs derives them)."""

    range: float
    fix_age: float
    saturation: float
    reacquired_age: float = math.inf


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
        Alarm.REACQUIRED: replace(nominal, reacquired_age=1.0),
    }
    for alarm, o in cases.items():
        assert set(active_conditions(o, params, None)) == {alarm}
    assert set(active_conditions(None, params, "boom")) == {Alarm.FAULT}


def test_the_details_name_the_localisation_and_tell_the_numbers_apart() -> None:
    params = preset("paper").params
    g = params.guidance
    threshold = g.r_safe - g.alarm_close_margin
    just_under = Readings(range=threshold - 0.004, fix_age=0.0, saturation=0.5)
    detail = active_conditions(just_under, params, None)[Alarm.TOO_CLOSE]
    assert detail == f"range {threshold - 0.004:.3f} m < {threshold:.3f} m"
    lost = Readings(range=g.r_safe, fix_age=g.alarm_contact_lost_s + 1.0, saturation=0.5)
    for localisation, words in (("usbl", "no USBL fix"), ("visual", "no camera sighting")):
        p = with_changes(params, {"sensors.localisation": localisation})
        assert active_conditions(lost, p, None)[Alarm.CONTACT_LOST].startswith(words)


def test_too_far_on_an_ellipse_is_beyond_its_farthest_point() -> None:
    ellipse = {"guidance.path_shape": "ellipse", "guidance.ellipse_axes": [20.0, 4.0]}
    params = with_changes(preset("paper").params, ellipse)
    far_end = Readings(range=20.0 + params.guidance.alarm_far_m - 0.1, fix_age=0.0, saturation=0.5)
    assert active_conditions(far_end, params, None) == {}  # on the path's far end: no alarm
    beyond = replace(far_end, range=20.0 + params.guidance.alarm_far_m + 0.1)
    assert set(active_conditions(beyond, params, None)) == {Alarm.TOO_FAR}


def test_monitor_raises_at_once_and_clears_after_the_hold() -> None:
    monitor = AlarmMonitor(clear_after_s=1.0)
    raised = monitor.update(0.0, {Alarm.TOO_CLOSE: "range 1 m"})
    assert [(c.alarm, c.raised) for c in raised] == [(Alarm.TOO_CLOSE, True)]
    assert monitor.update(0.1, {Alarm.TOO_CLOSE: "range 0.9 m"}) == []  # no storm
    assert monitor.update(0.5, {}) == []  # flicker off: still held
    assert monitor.active == {Alarm.TOO_CLOSE: "range 0.9 m"}
    cleared = monitor.update(1.2, {})
    assert [(c.alarm, c.raised, c.t) for c in cleared] == [(Alarm.TOO_CLOSE, False, 1.2)]
    assert monitor.active == {}


def test_saturation_is_raised_only_after_a_second_over_the_limit() -> None:
    monitor = AlarmMonitor()
    over = {Alarm.SATURATION: "130 %"}
    assert monitor.update(2.0, over) == [] and monitor.update(2.9, over) == []  # a transient
    assert monitor.update(3.0, {}) == []  # the spell ends: the second starts again
    assert monitor.update(3.1, over) == [] and monitor.update(4.0, over) == []
    raised = monitor.update(4.2, over)
    assert [(c.alarm, c.raised, c.t) for c in raised] == [(Alarm.SATURATION, True, 4.2)]


def test_the_start_up_transient_raises_no_alarm() -> None:
    paper = preset("paper")  # seed 1: its start-up demand passes the thrust limit
    session = Session(replace(paper, params=with_changes(paper.params, {"seed": 1})))
    peak = 0.0
    for _ in range(600):  # 6 s, past the thrust peak at t = 2-3 s
        session.advance(0.01)
        peak = max(peak, session.outputs.saturation)
    assert peak > 1.0  # the demand did exceed the limit
    assert not [e for e in session.events if e.kind == "alarm"]
    assert "thrust demand" in render_status(session)


def test_chip_cells_and_event_log_tell_one_story_of_saturation() -> None:
    """Over the limit but not yet an alarm: amber cell, no chip, no event; an alarm: the chip,
    a red cell and the event (whose toast the view shows) together."""
    session = Session(preset("paper"))
    session.advance(0.01)
    over = session.outputs._replace(saturation=1.3)
    session.outputs = over
    status = render_status(session)
    assert "all nominal" in status and WARN_AMBER in status and ALARM_RED not in status
    changes = session.alarms.update(5.0, {Alarm.SATURATION: "130 %"})
    changes += session.alarms.update(6.1, {Alarm.SATURATION: "130 %"})
    assert [c.alarm for c in changes] == [Alarm.SATURATION]
    status = render_status(session)
    assert "all nominal" not in status and "thruster saturation" in status
    assert ALARM_RED in status  # the peak-thrust cell

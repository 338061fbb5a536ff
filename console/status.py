"""HTML of the status block (modes, clock, alarms), the scene legend and the event log.

Plain functions of a session's state: the panel sends a block again only when its text
changed.
"""

from __future__ import annotations

import html
import math
from collections.abc import Sequence

import numpy as np

from console import scene
from console.alarms import Alarm
from console.replay import LoggedMoment
from console.session import EVENTS_KEPT, Event, Session
from console.timeline import Replay, TimedEvent
from console.tuning import HEADING_NAMES, LOCALISATION_NAMES, POSITION_NAMES
from sim.loop import Outputs
from sim.params import HeadingMode, Localisation, PositionMode

EVENTS_SHOWN = 100  # the Events tab scrolls; the download has all kept (EVENTS_KEPT)
OK_GREEN, WARN_AMBER, ALARM_RED = "#2fbf71", "#ffb000", "#ff4d4f"
REPLAY_BLUE = "#5aa9ff"
ALARM_VALUES = frozenset(a.value for a in Alarm)

SPEEDS = {"¼": 0.25, "½": 0.5, "1": 1.0, "2": 2.0, "5": 5.0, "10": 10.0}  # Speed buttons
_SPEED_LABELS = {speed: label for label, speed in SPEEDS.items()}


def render_status(session: Session) -> str:
    """The status block: the active modes in words, clock, real-time factor, range, fix
    age, thrust demand and the alarm chips. The clock shows 10 ms steps while paused; the
    thrust demand is the largest thruster demand as a percentage of its limit (over 100 %:
    saturated).

    One truth for alarms: the chips are the session's active alarms (those the toasts and
    the event log announced), and a cell is red only while its alarm is active; a demand
    over the limit that is not (yet) an alarm is amber."""
    g, rtf = session.state.guidance, session.rtf
    clock = [
        ("sim time", f"{session.state.t:.{2 if session.paused else 1}f} s"),
        ("rt factor", "paused" if session.paused else f"{rtf:.2f}×" if math.isfinite(rtf) else "—"),
        ("speed", f"{_SPEED_LABELS.get(session.speed, f'{session.speed:g}')}×"),  # as its button
    ]
    return _status(
        session.outputs,
        (g.position_mode, g.heading_mode),
        clock,
        session.alarms.active,
        _run_state(session),
        _fault_banner(session.fault),
    )


def render_replay_status(moment: LoggedMoment, replay: Replay, session: Session) -> str:
    """The status block of a replayed moment: what the live status showed then (its
    alarms from the event log), under a line saying where the live simulation is."""
    last = replay.history.span[1]
    clock = [
        ("replay t", f"{replay.t:.1f} s"),
        ("recorded to", f"{last:.1f} s"),
        ("playback", f"{replay.rate:g}× · {'playing' if replay.playing else 'paused'}"),
    ]
    alarms = alarms_at(replay.history.events_until(replay.t))
    live = "paused" if session.paused else "stopped" if session.fault else "running"
    source = "" if replay.live else f" of {replay.history.name}"
    banner = (
        f"<div style='font-size:13px;font-weight:700;color:{REPLAY_BLUE};margin-bottom:4px'>"
        f"REPLAY{html.escape(source)} t = {replay.t:.1f} s · live {live} at "
        f"{session.state.t:.1f} s</div>"
    )
    modes = (moment.position_mode, moment.heading_mode)
    return _status(moment, modes, clock, alarms, _badge("REPLAY", REPLAY_BLUE), "", banner)


def alarms_at(events: Sequence[TimedEvent]) -> dict[Alarm, str]:
    """The alarms active after `events` (the session's "ALARM x: detail" and "cleared: x")."""
    active: dict[Alarm, str] = {}
    for event in events:
        name, _, detail = event.text.removeprefix("ALARM ").partition(": ")
        if event.kind == "alarm" and name in ALARM_VALUES:
            active[Alarm(name)] = detail
        elif event.kind == "clear" and detail in ALARM_VALUES:
            active.pop(Alarm(detail), None)
    return active


def _status(
    o: Outputs | LoggedMoment | None,
    modes: tuple[PositionMode, HeadingMode],
    clock: list[tuple[str, str]],
    alarms: dict[Alarm, str],
    badge: str,
    fault: str,
    banner: str = "",
) -> str:
    flagged = {ALARM_CELLS[a] for a in alarms if a in ALARM_CELLS}
    cells = [
        *clock,
        ("range", f"{o.range:.2f} m" if o else "—"),
        ("fix age", f"{o.fix_age:.1f} s" if o else "—"),
        ("thrust demand", f"{100 * o.saturation:.0f} %" if o else "—"),
    ]
    if o is not None and o.params.sensors.localisation is not Localisation.USBL:
        cells.append(("locating by", LOCALISATION_NAMES[o.params.sensors.localisation]))
    if o is not None and o.poor_geometry:
        cells.append(("range geometry", "poor: orbit the diver"))
        flagged.add("range geometry")

    def color(key: str) -> str | None:
        if key in flagged:
            return ALARM_RED
        return WARN_AMBER if key == "thrust demand" and o is not None and o.saturation > 1 else None

    return _STATUS_TEMPLATE.format(
        banner=banner,
        position=html.escape(position_words(modes[0], o)),
        heading=html.escape(heading_words(modes[1], o)),
        run=badge,
        cells="".join(_cell(k, v, color(k)) for k, v in cells),
        chips=_chips(alarms),
        fault=fault,
    )


ALARM_CELLS = {
    Alarm.TOO_CLOSE: "range",
    Alarm.TOO_FAR: "range",
    Alarm.CONTACT_LOST: "fix age",
    Alarm.REACQUIRED: "fix age",
    Alarm.SATURATION: "thrust demand",
}
SEVERE = (Alarm.FAULT, Alarm.TOO_CLOSE, Alarm.CONTACT_LOST)
HOLD_TOLERANCE_M = 0.5  # R2: within this of the goal counts as there


def position_words(mode: PositionMode, o: Outputs | LoggedMoment | None) -> str:
    """The position mode and what it is doing, e.g. "R2 · going to the site, 12.3 m to go"."""
    if o is None:
        return POSITION_NAMES[mode]
    if mode is PositionMode.FOLLOW:
        return (
            f"R1 · following the diver at {o.range:.1f} m (r_safe {o.params.guidance.r_safe:g} m)"
        )
    to_go = float(np.linalg.norm(o.eta[:3] - o.p_d_site))  # p_d_site is the R2 goal
    if mode is PositionMode.GO_TO:
        if to_go <= HOLD_TOLERANCE_M:
            return f"R2 · at the site (off by {to_go:.1f} m)"
        return f"R2 · going to the site, {to_go:.1f} m to go"
    return f"R2 · holding position (off by {to_go:.1f} m)"


def heading_words(mode: HeadingMode, o: Outputs | LoggedMoment | None) -> str:
    """The heading mode; for the paper's schedule, which half of it is on."""
    name = HEADING_NAMES[mode]
    if mode is not HeadingMode.AUTO or o is None:
        return name
    near = o.params.guidance.near_distance
    distance = float(np.linalg.norm(o.eta[:3] - o.p_d))
    phase = (
        "facing the site"
        if distance <= near
        else "along the approach"
        if distance >= 2 * near
        else "turning to the site"
    )
    return f"{name}: now {phase}"


def _run_state(session: Session) -> str:
    if session.fault is not None:
        return _badge("STOPPED", ALARM_RED)
    if session.paused:
        return _badge("PAUSED", WARN_AMBER)
    return _badge("RUNNING", OK_GREEN)


def _badge(text: str, color: str) -> str:
    return (
        f"<span style='flex:none;margin-top:2px;font-size:11px;font-weight:700;"
        f"letter-spacing:.08em;padding:1px 7px;border-radius:4px;background:{color};"
        f"color:#0b1418'>{text}</span>"
    )


def _cell(key: str, value: str, color: str | None) -> str:
    shown = f"color:{color};font-weight:700;" if color else ""
    return (
        "<div><div style='font-size:10px;color:#8795a1;text-transform:uppercase;"
        f"letter-spacing:.06em'>{key}</div><div style='font-size:14px;{shown}"
        f"font-variant-numeric:tabular-nums'>{html.escape(value)}</div></div>"
    )


def _chips(alarms: dict[Alarm, str]) -> str:
    if not alarms:
        return _chip("all nominal", OK_GREEN)
    return "".join(
        _chip(alarm.value, ALARM_RED if alarm in SEVERE else WARN_AMBER, detail)
        for alarm, detail in alarms.items()
    )


def _chip(text: str, color: str, title: str = "") -> str:
    return (
        f"<span title='{html.escape(title)}' style='display:inline-block;margin:2px 4px 0 0;"
        "padding:2px 8px;border-radius:10px;font-size:11px;font-weight:600;"
        f"background:{color}22;color:{color};border:1px solid {color}'>"
        f"{html.escape(text)}</span>"
    )


def _fault_banner(fault: str | None) -> str:
    if fault is None:
        return ""
    return (
        f"<div style='margin-top:6px;padding:6px 8px;border-radius:6px;background:{ALARM_RED}26;"
        f"border:1px solid {ALARM_RED};font-size:12px'><b>Simulation stopped.</b> "
        f"{html.escape(fault)}<br>Press <b>Restart</b>, or <b>Reset to defaults</b> (Data)."
        "</div>"
    )


# The mode lines keep room for two lines each: as they wrap, the buttons below stay put
# (a click aimed at a gesture button landed on its neighbour when they moved by a line).
_STATUS_TEMPLATE = (
    "<div style='font-family:Inter,Helvetica,sans-serif;color:#e8edf1;padding:2px 0 4px'>"
    "{banner}<div style='font-size:15px;font-weight:700;display:flex;gap:8px;"
    "align-items:flex-start;line-height:1.3;min-height:2.6em'>"
    "<div style='flex:1'>{position}</div>{run}</div>"
    "<div style='font-size:12px;color:#9aa7b0;margin-bottom:6px;line-height:1.3;"
    "min-height:2.6em'>{heading}</div>"
    "<div style='display:grid;grid-template-columns:1fr 1fr 1fr;gap:6px 10px'>{cells}</div>"
    "<div style='margin-top:6px'>{chips}</div>{fault}</div>"
)


LEGEND = (
    (scene.AUV_COLOR, "AUV and its trail (body axes x fwd, y right, z down)"),
    (scene.DIVER_COLOR, "diver and its trail"),
    (scene.ESTIMATE_COLOR, "diver estimate with its 3σ ellipsoid"),
    (scene.P_D_COLOR, "path at r_safe around the estimate, p_d(γ)"),
    (scene.P_D_SITE_COLOR, "p_d(γ_d): the path point nearest the site"),
    (scene.FIX_COLOR, "USBL fixes, fading with age"),
    (scene.CURRENT_COLOR, "true current"),
    (scene.CURRENT_HAT_COLOR, "estimated current"),
)


def render_legend() -> str:
    rows = "".join(
        f"<div style='display:flex;align-items:center;gap:8px'><span style='width:10px;"
        f"height:10px;border-radius:50%;background:rgb{color};flex:none'></span>{text}</div>"
        for color, text in LEGEND
    )
    return (
        "<div style='font-family:Inter,Helvetica,sans-serif;font-size:11.5px;color:#c4ccd3;"
        f"line-height:1.6;margin-top:4px'>{rows}<div style='color:#8795a1;margin-top:4px'>"
        f"AUV drawn ×{scene.AUV_SCALE:g}, diver ×{scene.MODEL_SCALE:g}. NED frame: north, "
        "east, depth down.</div></div>"
    )


def render_events(events: list[Event], in_download: int = 0, not_kept: int = 0) -> str:
    """`events` newest first, then what is left out: `in_download` older events that only
    the download holds, and `not_kept` older still that the session no longer keeps."""
    colors = {"alarm": ALARM_RED, "error": ALARM_RED, "clear": OK_GREEN, "retask": "#2bb3c0"}
    rows = "".join(
        f"<div style='display:flex;gap:8px'><span style='color:#8795a1;min-width:56px;"
        f"text-align:right;font-variant-numeric:tabular-nums'>{e.t:.1f} s</span>"
        f"<span style='color:{colors.get(e.kind, '#d0d7dd')}'>{html.escape(e.text)}</span></div>"
        for e in reversed(events)
    )
    left_out = []
    if in_download:
        left_out.append(f"{in_download} earlier events: in the download below.")
    if not_kept:
        left_out.append(
            f"{not_kept} events before those are not kept (the latest {EVENTS_KEPT} are)."
        )
    notes = "".join(f"<div style='color:#8795a1;margin-top:4px'>{n}</div>" for n in left_out)
    return (
        "<div style='font-family:Inter,Helvetica,sans-serif;font-size:12px;"
        f"line-height:1.5'>{rows or 'no events yet'}{notes}</div>"
    )

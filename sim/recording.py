"""A run as an MCAP recording that Foxglove and Lichtblick open (written with foxglove-sdk).

Everything is stamped with simulation time: log_time = t (ns from t = 0).

| topic              | schema                  | what                                            |
|--------------------|-------------------------|-------------------------------------------------|
| /tf_static         | foxglove.FrameTransform | view -> world; world is NED, view (x north, y   |
|                    |                         | west, z up) is the frame to display it from     |
| /tf/auv            | foxglove.FrameTransform | world -> auv, the pose of {B}                   |
| /tf/diver          | foxglove.FrameTransform | world -> diver, heading along its velocity      |
| /scene/bodies      | foxglove.SceneUpdate    | AUV and diver boxes, locked to their frames     |
| /scene/guidance    | foxglove.SceneUpdate    | estimate, 3-sigma ellipsoid, the path (R_t),   |
|                    |                         | p_d(gamma), p_d(gamma_d), the mission site      |
| /scene/fixes       | foxglove.SceneUpdate    | USBL fixes of the last FIXES_SHOWN_S, fading    |
| /signals/<group>   | JSON with a JSON schema | the run.csv columns, one channel per group      |
| /signals/errors    | JSON with a JSON schema | the error norms of the paper's Fig. 7           |
| /log               | foxglove.Log            | modes, gestures, parameter changes, alarms      |
| /params            | JSON with a JSON schema | the settings from t on: the run's, each change's |

Each topic's latest message describes its part of the scene completely, so a player that
seeks shows the right scene from the last message of each topic.
Metadata records "scenario" and "metrics"; attachments params.json (the settings at the
end) and metrics.json. The path, the site and the range error of each row are drawn with
the settings that row was run with (`ParamChanges`), as the console's replay draws them.
The 3-sigma ellipsoid is axis-aligned from the logged per-axis variances: the tracker's
position covariance is diagonal (diagonal P0 and R, per-axis Q; eq. 3-8), so it is exact.
"""

from __future__ import annotations

import io
import json
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import foxglove
import numpy as np
from foxglove.channels import FrameTransformChannel, LogChannel, SceneUpdateChannel
from foxglove.messages import (
    Color,
    CubePrimitive,
    CylinderPrimitive,
    FrameTransform,
    LinePrimitive,
    LinePrimitiveLineType,
    Log,
    LogLevel,
    Point3,
    Pose,
    Quaternion,
    SceneEntity,
    SceneUpdate,
    SpherePrimitive,
    TextPrimitive,
    Timestamp,
    Vector3,
)

from sim import log as signal_log
from sim.config import to_dict
from sim.frames import rot_to_quat, rot_zyx
from sim.guidance import ellipse_point, path_axes, yaw_rotate
from sim.log import HEADING_MODES, INDEX, POSITION_MODES, SIGNALS, UNITS
from sim.params import SimParams

SCENE_PERIOD_S = 0.1  # scene and transforms at most at 10 Hz; signals at every log row
FIXES_SHOWN_S = 12.0  # a fix fades out over this (as in the console)
CIRCLE_POINTS = 96
AUV_BOX_M = (0.46, 0.58, 0.25)  # BlueROV2 Heavy, body x forward, y right, z down
DIVER_BOX_M = (1.8, 0.58, 0.5)
# view -> world: a half turn about north, so NED's z down is drawn down
VIEW_TO_WORLD = Quaternion(x=1.0, y=0.0, z=0.0, w=0.0)

# run.csv signal groups, one JSON channel each: the first column of each `sim.log.SIGNALS`
# entry names its group (an entry missing here fails at import).
_GROUP_OF_ENTRY = {
    "x": "vehicle",
    "u": "vehicle",
    "p": "vehicle",
    "diver_x": "diver",
    "diver_vx": "diver",
    "diver_hat_x": "diver",
    "diver_hat_vx": "diver",
    "diver_var_x": "diver",
    "diver_var_vx": "diver",
    "range": "diver",
    "fix_age": "diver",
    "reacquisitions": "diver",
    "manoeuvre_probability": "diver",
    "r_sigma": "diver",
    "p_d_x": "path",
    "p_d_site_x": "path",
    "gamma": "path",
    "psi_t": "path",
    "e_p_x": "path",
    "v_p": "path",
    "u_d": "path",
    "phi": "attitude",
    "attitude_error": "attitude",
    "v_theta": "attitude",
    "p_ref": "attitude",
    "current_x": "current",
    "current_hat_x": "current",
    "tau_X": "thrusters",
    "tau_K": "thrusters",
    "thrust_1": "thrusters",
    "saturation": "thrusters",
    "saturated_steps": "thrusters",
    "position_mode": "modes",
    "heading_mode": "modes",
}
GROUPS: dict[str, tuple[str, ...]] = {}
for _names, _, _ in SIGNALS[1:]:  # every entry but t, which every message carries
    GROUPS.setdefault(_GROUP_OF_ENTRY[_names[0]], ())
    GROUPS[_GROUP_OF_ENTRY[_names[0]]] += _names
MODE_NAMES = {"position_mode": POSITION_MODES, "heading_mode": HEADING_MODES}

# kind of a console event -> log level; any other kind is Info
LEVELS = {"alarm": LogLevel.Warning, "error": LogLevel.Error}


@dataclass(frozen=True)
class RunEvent:
    """One line of a run's event log: sim time, kind (mode, retask, change, alarm, clear,
    session, error) and text."""

    t: float
    kind: str
    text: str


@dataclass(frozen=True)
class RunRecord:
    """What a recording is made of."""

    log: signal_log.Log
    params: SimParams
    scenario_name: str
    fixes: Sequence[tuple[float, np.ndarray]] = ()  # (t, fix in {N})
    events: Sequence[RunEvent] = ()
    metrics: dict[str, float] | None = None
    # (t, params for the rows logged after t), the run's start first; empty: `params` all along
    param_changes: Sequence[tuple[float, SimParams]] = ()

    @cached_property
    def settings(self) -> ParamChanges:
        return ParamChanges.of(self.params, self.param_changes)


@dataclass(frozen=True)
class ParamChanges:
    """The settings each row of a run was run with: `changes` holds (t, params for the rows
    logged after t), the run's start first."""

    changes: tuple[tuple[float, SimParams], ...]

    @staticmethod
    def of(params: SimParams, changes: Sequence[tuple[float, SimParams]] = ()) -> ParamChanges:
        """`changes`, or `params` all along if there are none."""
        return ParamChanges(tuple(changes) or ((-math.inf, params),))

    @cached_property
    def times(self) -> np.ndarray:
        return np.array([t for t, _ in self.changes])

    def at(self, t: float) -> SimParams:
        """Those of the last change before `t` (the earliest kept, for a t before them all)."""
        return self.changes[int(self.index(t))][1]

    def index(self, t: np.ndarray | float) -> np.ndarray:
        """The index in `changes` of `at` each time in `t`."""
        return np.maximum(np.searchsorted(self.times, t, side="left") - 1, 0)

    def of_rows(self, t: np.ndarray) -> list[SimParams]:
        """`at` each time in `t`."""
        return [self.changes[i][1] for i in self.index(t).tolist()]


def ns(t: float) -> int:
    return round(t * 1e9)


def mode_events(log: signal_log.Log) -> list[RunEvent]:
    """The position and heading modes at t = 0 and at each change, from the log."""
    events = []
    for column, names in MODE_NAMES.items():
        modes = log.column(column)
        if not len(modes):
            continue
        changes = [0, *np.flatnonzero(np.diff(modes) != 0) + 1]
        for i in changes:
            label = column.replace("_", " ")
            events.append(
                RunEvent(float(log.column("t")[i]), "mode", f"{label} {names[int(modes[i])].value}")
            )
    return sorted(events, key=lambda e: e.t)


def mcap_bytes(record: RunRecord) -> bytes:
    buffer = io.BytesIO()
    write_mcap(buffer, record)
    return buffer.getvalue()


def write_mcap(target: Path | io.BytesIO, record: RunRecord) -> None:
    """Write `record` as MCAP to a path (replaced if it exists: stage it, `sim.log.staged`)
    or into a BytesIO."""
    context = foxglove.Context()  # its own: concurrent recordings never share a channel
    sink = target if isinstance(target, io.BytesIO) else str(target)
    with foxglove.open_mcap(sink, allow_overwrite=True, context=context) as writer:
        _write_metadata(writer, record)
        _write_transforms(context, record.log)
        _write_scene(context, record)
        _write_signals(context, record.log)
        _write_errors(context, record)
        _write_events(context, record.events)
        _write_params(context, record)


def _write_metadata(writer: foxglove.MCAPWriter, record: RunRecord) -> None:
    p = record.params
    scenario = {
        "name": record.scenario_name,
        "seed": str(p.seed),
        "duration_s": f"{p.duration:g}",
        "dt_s": f"{p.dt:g}",
        "log_every": str(p.log_every),
        "r_safe_m": f"{p.guidance.r_safe:g}",
    }
    writer.write_metadata("scenario", scenario)
    params_json = json.dumps(_params_table(p), indent=2).encode()
    writer.attach(
        log_time=0,
        create_time=0,
        name="params.json",
        media_type="application/json",
        data=params_json,
    )
    if record.metrics:
        figures = {k: (v if math.isfinite(v) else None) for k, v in record.metrics.items()}
        writer.write_metadata(
            "metrics", {k: f"{v:.9g}" if v is not None else "nan" for k, v in figures.items()}
        )
        writer.attach(
            log_time=0,
            create_time=0,
            name="metrics.json",
            media_type="application/json",
            data=json.dumps(figures, indent=2).encode(),
        )


def scene_rows(log: signal_log.Log) -> np.ndarray:
    """Indices of the rows drawn: the first, then one at least SCENE_PERIOD_S after the last."""
    t = log.column("t")
    keep, next_t = [], -math.inf
    for i, ti in enumerate(t.tolist()):
        if ti >= next_t - 1e-9:
            keep.append(i)
            next_t = ti + SCENE_PERIOD_S
    return np.array(keep, int)


def _vector(v: Sequence[float]) -> Vector3:
    return Vector3(x=float(v[0]), y=float(v[1]), z=float(v[2]))


def _point(v: Sequence[float]) -> Point3:
    return Point3(x=float(v[0]), y=float(v[1]), z=float(v[2]))


def _quaternion(wxyz: Sequence[float]) -> Quaternion:
    return Quaternion(w=float(wxyz[0]), x=float(wxyz[1]), y=float(wxyz[2]), z=float(wxyz[3]))


def _color(rgb: tuple[int, int, int], a: float = 1.0) -> Color:
    return Color(r=rgb[0] / 255, g=rgb[1] / 255, b=rgb[2] / 255, a=a)


def _pose(p: Sequence[float] = (0.0, 0.0, 0.0)) -> Pose:
    return Pose(position=_vector(p), orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0))


def _write_transforms(context: foxglove.Context, log: signal_log.Log) -> None:
    static = FrameTransformChannel("/tf_static", context=context)
    auv = FrameTransformChannel("/tf/auv", context=context)
    diver = FrameTransformChannel("/tf/diver", context=context)
    static.log(
        FrameTransform(parent_frame_id="view", child_frame_id="world", rotation=VIEW_TO_WORLD),
        log_time=0,
    )
    rows = log.rows()[scene_rows(log)]
    pose = rows[:, [INDEX[c] for c in ("x", "y", "z", "phi", "theta", "psi")]]
    diver_p = rows[:, [INDEX[c] for c in ("diver_x", "diver_y", "diver_z")]]
    diver_yaw = _held_heading(rows[:, [INDEX["diver_vx"], INDEX["diver_vy"]]])
    for t, eta, p, yaw in zip(rows[:, 0].tolist(), pose, diver_p, diver_yaw, strict=True):
        time = ns(t)
        auv.log(_transform("auv", eta[:3], rot_to_quat(rot_zyx(*eta[3:]))), log_time=time)
        diver.log(_transform("diver", p, rot_to_quat(rot_zyx(0.0, 0.0, yaw))), log_time=time)


def _transform(child: str, p: np.ndarray, wxyz: np.ndarray) -> FrameTransform:
    return FrameTransform(
        parent_frame_id="world",
        child_frame_id=child,
        translation=_vector(p),
        rotation=_quaternion(wxyz),
    )


def _held_heading(v_xy: np.ndarray, min_speed: float = 0.02) -> list[float]:
    """Heading of each horizontal velocity, the last one held while slower than min_speed."""
    yaw, out = 0.0, []
    for vx, vy in v_xy.tolist():
        if math.hypot(vx, vy) >= min_speed:
            yaw = math.atan2(vy, vx)
        out.append(yaw)
    return out


AUV_COLOR = (255, 176, 0)
DIVER_COLOR = (240, 244, 248)
ESTIMATE_COLOR = (43, 179, 192)
P_D_COLOR = (255, 214, 10)
P_D_SITE_COLOR = (150, 110, 255)
FIX_COLOR = (255, 70, 160)
SITE_COLOR = (225, 30, 40)


def _text(p: Sequence[float], text: str, color: tuple[int, int, int]) -> TextPrimitive:
    return TextPrimitive(
        pose=_pose(p),
        billboard=True,
        font_size=14.0,
        scale_invariant=True,
        color=_color(color),
        text=text,
    )


def _body(frame: str, size: tuple[float, float, float], color: tuple[int, int, int]) -> SceneEntity:
    return SceneEntity(
        frame_id=frame,
        id=frame,
        frame_locked=True,
        cubes=[CubePrimitive(pose=_pose(), size=_vector(size), color=_color(color))],
        texts=[_text((0.0, 0.0, -1.0), {"auv": "AUV"}.get(frame, frame), color)],  # -z: up
    )


def _sphere(
    p: Sequence[float], diameter: Sequence[float], color: tuple[int, int, int], a: float = 1.0
) -> SpherePrimitive:
    return SpherePrimitive(pose=_pose(p), size=_vector(diameter), color=_color(color, a))


def _path(center: Sequence[float], axes: tuple[float, float], psi_t: float) -> LinePrimitive:
    """The path around the diver estimate: the ellipse (a circle if a = b) turned by R_t."""
    gamma = np.linspace(0.0, 2.0 * np.pi, CIRCLE_POINTS, endpoint=False).tolist()
    return LinePrimitive(
        type=LinePrimitiveLineType.LineLoop,
        pose=_pose(center),
        thickness=2.5,
        scale_invariant=True,
        points=[_point(yaw_rotate(psi_t, ellipse_point(*axes, x)[0])) for x in gamma],
        color=_color(P_D_COLOR),
    )


def _guidance(row: np.ndarray, params: SimParams) -> SceneEntity:
    """The guidance entity of one log row: everything of the scene that is not a body."""

    def at(prefix: str) -> np.ndarray:
        return row[[INDEX[prefix + axis] for axis in "xyz"]]

    p_hat, p_d, p_d_site = at("diver_hat_"), at("p_d_"), at("p_d_site_")
    sigma = np.sqrt(np.maximum(at("diver_var_"), 0.0))
    site = np.array(params.guidance.site_n, float)
    up = np.array([0.0, 0.0, -1.0])  # NED
    return SceneEntity(
        frame_id="world",
        id="guidance",
        spheres=[
            _sphere(p_hat, (0.3,) * 3, ESTIMATE_COLOR),
            _sphere(p_hat, 2.0 * 3.0 * sigma, ESTIMATE_COLOR, 0.22),  # size is the diameter
            _sphere(p_d, (0.44,) * 3, P_D_COLOR),
            _sphere(p_d_site, (0.36,) * 3, P_D_SITE_COLOR),
        ],
        lines=[_path(p_hat, path_axes(params.guidance), float(row[INDEX["psi_t"]]))],
        cylinders=[
            CylinderPrimitive(
                pose=_pose(site + 0.8 * up),
                size=_vector((0.8, 0.8, 1.6)),
                bottom_scale=1.0,
                top_scale=0.0,
                color=_color(SITE_COLOR),
            )
        ],
        texts=[
            _text(p_hat + 0.8 * up, "diver estimate", ESTIMATE_COLOR),
            _text(p_d + 0.4 * up, "p_d(γ)", P_D_COLOR),
            _text(p_d_site - 0.4 * up, "p_d(γ_d)", P_D_SITE_COLOR),
            _text(site + 2.6 * up, "mission site", SITE_COLOR),
        ],
    )


def _write_scene(context: foxglove.Context, record: RunRecord) -> None:
    bodies = SceneUpdateChannel("/scene/bodies", context=context)
    guidance = SceneUpdateChannel("/scene/guidance", context=context)
    fixes = SceneUpdateChannel("/scene/fixes", context=context)
    bodies.log(
        SceneUpdate(
            entities=[_body("auv", AUV_BOX_M, AUV_COLOR), _body("diver", DIVER_BOX_M, DIVER_COLOR)]
        ),
        log_time=0,
    )
    rows = record.log.rows()[scene_rows(record.log)]
    for row, params in zip(rows, record.settings.of_rows(rows[:, 0]), strict=True):
        guidance.log(SceneUpdate(entities=[_guidance(row, params)]), log_time=ns(float(row[0])))
    shown, first = list(record.fixes), 0
    for i, (t, _) in enumerate(shown):
        while shown[first][0] <= t - FIXES_SHOWN_S:
            first += 1
        spheres = [
            _sphere(z, (0.14,) * 3, FIX_COLOR, 1.0 - (t - tf) / FIXES_SHOWN_S)
            for tf, z in shown[first : i + 1]
        ]
        fixes.log(
            SceneUpdate(entities=[SceneEntity(frame_id="world", id="usbl_fixes", spheres=spheres)]),
            log_time=ns(t),
        )


def _signal_schema(group: str, names: tuple[str, ...]) -> dict:
    properties = {"t": {"type": "number", "description": "s"}}
    for name in names:
        properties[name] = {"type": ["number", "null"], "description": UNITS[INDEX[name]]}
        if name in MODE_NAMES:
            properties[name + "_name"] = {"type": "string"}
    return {
        "title": f"auv_sim.{group}",
        "type": "object",
        "properties": properties,
        "required": ["t", *names],
    }


def _write_signals(context: foxglove.Context, log: signal_log.Log) -> None:
    channels = {
        group: foxglove.Channel(
            f"/signals/{group}", schema=_signal_schema(group, names), context=context
        )
        for group, names in GROUPS.items()
    }
    columns = {group: [INDEX[n] for n in names] for group, names in GROUPS.items()}
    for row in log.rows().tolist():
        time = ns(row[0])
        for group, channel in channels.items():
            message = {"t": row[0]}
            for name, i in zip(GROUPS[group], columns[group], strict=True):
                value = row[i]
                message[name] = value if math.isfinite(value) else None
                if name in MODE_NAMES and math.isfinite(value):
                    message[name + "_name"] = MODE_NAMES[name][int(value)].value
            channel.log(message, log_time=time)


def error_signals(log: signal_log.Log, settings: ParamChanges) -> dict[str, np.ndarray]:
    """The error norms of the paper's Fig. 7 (as in report.png), one array per name; r_safe
    and the site of each row are those it was run with (`settings`)."""

    def norm(a: str, b: str) -> np.ndarray:
        cols = lambda prefix: log.columns(*(prefix + axis for axis in "xyz"))  # noqa: E731
        return np.linalg.norm(cols(a) - cols(b), axis=1)

    which = settings.index(log.column("t"))
    site = np.array([p.site for _, p in settings.changes])[which]
    r_safe = np.array([p.guidance.r_safe for _, p in settings.changes])[which]
    bearing = np.arctan2(site[:, 1] - log.column("y"), site[:, 0] - log.column("x"))
    return {
        "range_error": log.column("range") - r_safe,
        "e_p_norm": np.linalg.norm(log.columns("e_p_x", "e_p_y", "e_p_z"), axis=1),
        "diver_position_error": norm("diver_hat_", "diver_"),
        "diver_velocity_error": norm("diver_hat_v", "diver_v"),
        "diver_3sigma": 3.0 * np.sqrt(log.columns(*(f"diver_var_{a}" for a in "xyz")).sum(1)),
        "current_error": norm("current_hat_", "current_"),
        "bearing_to_site_error": (log.column("psi") - bearing + np.pi) % (2 * np.pi) - np.pi,
    }


ERROR_UNITS = {
    "range_error": "m",
    "e_p_norm": "m",
    "diver_position_error": "m",
    "diver_velocity_error": "m/s",
    "diver_3sigma": "m",
    "current_error": "m/s",
    "bearing_to_site_error": "rad",
}


def _write_errors(context: foxglove.Context, record: RunRecord) -> None:
    schema = {
        "title": "auv_sim.errors",
        "type": "object",
        "properties": {"t": {"type": "number", "description": "s"}}
        | {k: {"type": ["number", "null"], "description": u} for k, u in ERROR_UNITS.items()},
        "required": ["t", *ERROR_UNITS],
    }
    channel = foxglove.Channel("/signals/errors", schema=schema, context=context)
    log = record.log
    errors = error_signals(log, record.settings)
    table = np.column_stack([log.column("t"), *(errors[k] for k in ERROR_UNITS)])
    for row in table.tolist():
        message = {"t": row[0]} | {
            k: (v if math.isfinite(v) else None) for k, v in zip(ERROR_UNITS, row[1:], strict=True)
        }
        channel.log(message, log_time=ns(row[0]))


def _write_events(context: foxglove.Context, events: Iterable[RunEvent]) -> None:
    channel = LogChannel("/log", context=context)
    for event in events:
        stamp = Timestamp.from_epoch_secs(event.t)  # sim time, as every log_time
        level = LEVELS.get(event.kind, LogLevel.Info)
        channel.log(
            Log(timestamp=stamp, level=level, message=event.text, name=event.kind),
            log_time=ns(event.t),
        )


PARAMS_TOPIC = "/params"
PARAMS_SCHEMA = {
    "title": "auv_sim.params",
    "type": "object",
    "properties": {
        "t": {"type": "number", "description": "s; the settings of the rows after it"},
        "params": {"type": "object", "description": "a scenario file's [params] table"},
    },
    "required": ["t", "params"],
}


def _write_params(context: foxglove.Context, record: RunRecord) -> None:
    """The settings from the start (t = 0), then at each change."""
    channel = foxglove.Channel(PARAMS_TOPIC, schema=PARAMS_SCHEMA, context=context)
    for t, params in record.settings.changes:
        t = max(t, 0.0)
        channel.log({"t": t, "params": _params_table(params)}, log_time=ns(t))


def _params_table(params: SimParams) -> dict:
    """`params` as a scenario file's [params] table of JSON values."""
    return json.loads(json.dumps(to_dict(params), default=str))

"""The values an operator can tune, with units and the bounds the server enforces.

viser trusts its clients, so every value from a browser goes through `Bounded.clamp`
before it becomes a command: not a finite number -> rejected, outside [lo, hi] -> clamped.
A `ParamSlider` edits one `SimParams` field over that field's own range
(`sim.config.field_range`), narrowed where the range is far wider than useful. Vector
values (current, diver swimming, dragged positions) are entered as bounded components.

`EvaluationPanel` is the Tuning tab's "Evaluate over N seeds": the session's settings and
the scenario's default gains on the same seeds, run by `console.evaluation` in a background
process, shown as a table and a figure that stay (marked stale once the settings change).
"""

from __future__ import annotations

import dataclasses
import html
import math
import threading
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np
import viser

from console.evaluation import (
    CANDIDATE_COLOR,
    DEFAULTS_COLOR,
    EvalRequest,
    Evaluator,
    Job,
    JobState,
    JobStatus,
    Outcome,
    evaluated,
    shared_evaluator,
)
from sim.commands import Gesture
from sim.config import Scenario, field_range
from sim.params import (
    HeadingMode,
    Localisation,
    PathAnchor,
    PathShape,
    PositionMode,
    SimParams,
    TargetFrame,
    UsblModel,
)

if TYPE_CHECKING:
    from console.session import Session

SEABED_DEPTH_M = 45.0  # drawn seabed; dragged objects stay between surface and seabed
AREA_HALF_WIDTH_M = 150.0  # dragged objects stay within +-this north and east


@dataclass(frozen=True)
class Bounded:
    label: str  # with its unit
    lo: float
    hi: float
    step: float
    hint: str = ""

    def snap(self, x: float) -> float:
        """x inside the bounds, on the grid of `step` (what the slider can show)."""
        return round(min(max(round(x / self.step) * self.step, self.lo), self.hi), 9)

    def clamp(self, value: object) -> float | None:
        """`value` as a float inside [lo, hi], or None if it is not a finite number."""
        if isinstance(value, bool) or not isinstance(value, int | float | str):
            return None
        try:
            x = float(value)
        except ValueError:
            return None
        return min(max(x, self.lo), self.hi) if math.isfinite(x) else None

    def refusal(self, value: object, kept: object) -> str:
        """What an operator is told of a typed `value` not taken as typed (`kept` instead)."""
        shown = f"{value:g}" if isinstance(value, int | float) else repr(value)
        wrong = "is outside" if self.clamp(value) is not None else "is not a number in"
        return f"{self.label}: {shown} {wrong} {self.lo:g} to {self.hi:g}; {kept} is used."


@dataclass(frozen=True)
class ParamSlider(Bounded):
    path: str = ""  # dotted SimParams field


def _slider(
    path: str,
    label: str,
    step: float,
    hint: str,
    lo: float = -math.inf,
    hi: float = math.inf,
) -> ParamSlider:
    """A slider over the field's own range, narrowed to [lo, hi] where that is huge."""
    field_lo, field_hi = field_range(path)
    lo, hi = max(lo, field_lo), min(hi, field_hi)
    if not lo < hi:
        raise ValueError(f"{path}: empty slider range inside [{field_lo}, {field_hi}]")
    return ParamSlider(label, lo, hi, step, hint, path)


GAIN_GROUPS: dict[str, tuple[ParamSlider, ...]] = {
    "Outer loop · path following (16)-(17)": (
        _slider("gains.k_p", "k_p [1/s]", 0.01, "position gain"),
        _slider("gains.lambda_p", "λ_p [m/s]", 0.01, "bound of the feedback speed"),
        _slider("gains.k_gamma", "k_γ [–]", 0.01, "path-parameter gain"),
        _slider("gains.rho_gamma", "ρ_γ [rad/s]", 0.01, "bound of the γ correction"),
        _slider("gains.k_gamma_tilde", "k_γ̃ [1/rad]", 0.01, "γ̃ gain"),
    ),
    "Attitude loop (25)": (_slider("gains.k_omega", "k_ω [1/s]", 0.01, "K_ω = k_ω I"),),
    "Inner loop (29)": (_slider("gains.kd_bandwidth", "K_d bandwidth [1/s]", 0.1, "K_d = bw · M"),),
    "Current observer": (
        _slider("gains.observer_l1", "L1 [1/s]", 0.01, "velocity gain"),
        _slider("gains.observer_l2", "L2 [1/s]", 0.01, "current gain"),
    ),
}

GUIDANCE_SLIDERS = (
    _slider("guidance.r_safe", "r_safe [m]", 0.1, "radius of the path around the diver"),
)

ALARM_SLIDERS = (
    _slider(
        "guidance.alarm_contact_lost_s",
        "Contact lost after [s]",
        0.5,
        "time without an accepted USBL fix",
        hi=60.0,
    ),
    _slider(
        "guidance.alarm_close_margin", "Too close margin [m]", 0.1, "alarm below r_safe minus this"
    ),
    _slider(
        "guidance.alarm_far_m", "Too far beyond [m]", 0.5, "alarm beyond r_safe plus this", hi=100.0
    ),
)

USBL_SLIDERS = (
    _slider("sensors.period_s", "Fix interval [s]", 0.1, "time between pings"),
    _slider("sensors.sigma_xyz", "Noise σ (paper) [m]", 0.01, "per axis", hi=3.0),
    _slider(
        "sensors.sigma_angle_deg",
        "Bearing σ (realistic) [°]",
        0.1,
        "bearing and elevation noise",
        hi=10.0,
    ),
    _slider("sensors.dropout_prob", "Dropout [–]", 0.01, "probability a fix is lost"),
)
USBL_MODELS = tuple(model.value for model in UsblModel)
LOCALISATIONS = tuple(means.value for means in Localisation)
LOCALISATION_NAMES = {"usbl": "USBL", "lbl": "LBL", "range_only": "range only", "visual": "camera"}
POSITION_NAMES = {
    PositionMode.FOLLOW: "R1 · follow the diver",
    PositionMode.HOLD: "R2 · stay here",
    PositionMode.GO_TO: "R2 · go to the site",
}
HEADING_NAMES = {
    HeadingMode.AUTO: "R3 · approach, then face the site",
    HeadingMode.FACE_SITE: "R3 · face the site",
    HeadingMode.FACE_DIVER: "R3 · face the diver",
    HeadingMode.ALONG_TRACK: "R3 · along the track",
    HeadingMode.VELOCITY_THEN_SITE: "R3 · along the velocity, then face the site",
}
GESTURE_NAMES = {g: g.value.replace("_", " ") for g in Gesture} | {Gesture.OK: "OK"}
LOCALISATION_SLIDERS = (
    _slider("sensors.lbl.sigma_range_m", "LBL range σ [m]", 0.01, "per transponder", hi=2.0),
    _slider("sensors.range_only.sigma_m", "Modem range σ [m]", 0.01, "range-only", hi=2.0),
    _slider("sensors.camera.visibility_m", "Camera visibility [m]", 0.5, "turbidity range"),
    _slider("sensors.camera.p_detect", "Camera p(detect) [–]", 0.01, "in view"),
)
PATH_CHOICES = (
    ("Path", "guidance.path_shape", tuple(v.value for v in PathShape),
     "circle of radius r_safe, or an ellipse with guidance.ellipse_axes"),
    ("Target frame", "guidance.target_frame", tuple(v.value for v in TargetFrame),
     "north: R_t = I; diver: turns with the diver's swimming direction (w_t ≠ 0)"),
    ("Settle at", "guidance.path_anchor", tuple(v.value for v in PathAnchor),
     "site: the point towards the site; fixed: anchor_deg in the target frame (90 = the "
     "diver's right); orbit: circle the diver (range-only)"),
)  # fmt: skip

MODEL_SLIDERS = (
    _slider(
        "model_error", "Model error [–]", 0.01, "fractional error of the controller's vehicle model"
    ),
)

ALL_PARAM_SLIDERS: tuple[ParamSlider, ...] = (
    *(s for group in GAIN_GROUPS.values() for s in group),
    *GUIDANCE_SLIDERS,
    *ALARM_SLIDERS,
    *USBL_SLIDERS,
    *LOCALISATION_SLIDERS,
    *MODEL_SLIDERS,
)


# How the event log names a change: the label the operator saw, the value with its unit.
CHANGE_NAMES: dict[str, str] = {
    "guidance.r_safe": "r_safe",
    "guidance.site_n": "mission site",
    "sensors.usbl_model": "USBL model",
    "sensors.period_s": "USBL fix interval",
    "sensors.sigma_xyz": "USBL noise σ",
    "sensors.sigma_angle_deg": "USBL bearing σ",
    "sensors.dropout_prob": "USBL dropout",
    "model_error": "model error",
    "diver.motion": "diver motion",
    "guidance.alarm_contact_lost_s": "contact-lost alarm after",
    "guidance.alarm_close_margin": "too-close margin",
    "guidance.alarm_far_m": "too-far alarm beyond",
}


def _unit(label: str) -> str:
    """The unit of a slider label "name [unit]" ('' for none or [–])."""
    unit = label.rpartition("[")[2].rstrip("]") if label.endswith("]") else ""
    return "" if unit in ("", "–", "-") else unit


def _slider_of(path: str) -> ParamSlider | None:
    return next((s for s in ALL_PARAM_SLIDERS if s.path == path), None)


def change_text(path: str, value: object) -> str:
    """One change as the event log says it, e.g. "USBL noise σ = 1.5 m" or "current =
    0.40 m/s towards 326°, 0.00 m/s down"."""
    if path == "current.v_n" and isinstance(value, tuple | list) and len(value) == 3:
        speed, towards, down = CURRENT.from_ned(tuple(float(v) for v in value))
        return f"current = {speed:.2f} m/s towards {towards % 360:.0f}°, {down:.2f} m/s down"
    slider = _slider_of(path)
    name = CHANGE_NAMES.get(path) or (slider.label.partition(" [")[0] if slider else path)
    unit = _unit(slider.label) if slider else ("m" if path == "guidance.site_n" else "")
    if isinstance(value, float):
        shown = f"{value:.3g}"
    elif isinstance(value, tuple | list):
        shown = "(" + ", ".join(f"{float(v):.3g}" for v in value) + ")"
    else:
        shown = str(getattr(value, "value", value))
    return f"{name} = {shown}" + (f" {unit}" if unit else "")


@dataclass(frozen=True)
class PolarVector:
    """A vector entered as horizontal speed, direction (towards, from north, clockwise)
    and vertical rate (positive down)."""

    speed: Bounded
    direction: Bounded
    vertical: Bounded

    def to_ned(
        self, speed: object, direction: object, vertical: object
    ) -> tuple[float, float, float] | None:
        parts = self.speed.clamp(speed), self.direction.clamp(direction)
        down = self.vertical.clamp(vertical)
        if None in parts or down is None:
            return None
        s, heading = parts
        angle = math.radians(heading)
        return (s * math.cos(angle), s * math.sin(angle), down)

    def from_ned(self, v: tuple[float, float, float]) -> tuple[float, float, float]:
        """(speed, direction, vertical) as the sliders show them: bounded, on their steps."""
        speed = math.hypot(v[0], v[1])
        direction = math.degrees(math.atan2(v[1], v[0])) if speed > 1e-9 else 0.0
        return (
            self.speed.snap(speed),
            self.direction.snap(direction),
            self.vertical.snap(v[2]),
        )


CURRENT = PolarVector(
    Bounded("Speed [m/s]", 0.0, 1.0, 0.01, "horizontal current speed"),
    Bounded("Towards [°]", -180.0, 180.0, 1.0, "direction the water flows to, from north"),
    Bounded("Vertical [m/s]", -0.2, 0.2, 0.01, "positive down"),
)

DIVER_SWIM = PolarVector(
    Bounded("Speed [m/s]", 0.0, 1.0, 0.01, "diver swimming speed"),
    Bounded("Heading [°]", -180.0, 180.0, 1.0, "from north, clockwise"),
    Bounded("Depth rate [m/s]", -0.3, 0.3, 0.01, "positive descends"),
)

POSITION = (
    Bounded("North [m]", -AREA_HALF_WIDTH_M, AREA_HALF_WIDTH_M, 0.1),
    Bounded("East [m]", -AREA_HALF_WIDTH_M, AREA_HALF_WIDTH_M, 0.1),
    Bounded("Depth [m]", 0.0, SEABED_DEPTH_M, 0.1),
)


def clamp_position(p: object) -> tuple[float, float, float] | None:
    """A dragged NED position inside the work area, or None if it is not three numbers."""
    if isinstance(p, np.ndarray):
        p = p.tolist()
    if not isinstance(p, tuple | list) or len(p) != 3:
        return None
    parts = [bound.clamp(x) for bound, x in zip(POSITION, p, strict=True)]
    return None if None in parts else (parts[0], parts[1], parts[2])


# -- evaluation over many seeds (the Tuning tab's "Evaluate over N seeds") ----------------

SEEDS = Bounded("Seeds", 5, 200, 5, "seeds 0 .. N-1; both gain sets meet the same ones")
SEEDS_DEFAULT = 50
DURATION_MIN_S = 10.0
DURATION_STEP_S = 10.0


def duration_bounds(scenario_duration: float) -> Bounded:
    """From 10 s (quick, but convergence takes about 30 s) up to the scenario's duration."""
    return Bounded(
        "Duration [s]",
        DURATION_MIN_S,
        max(scenario_duration, DURATION_MIN_S),
        DURATION_STEP_S,
        "simulated time per run, from t = 0",
    )


INTRO = (
    "Runs the session's settings (gains, r_safe, World tab) from t = 0 on N seeds, beside "
    "the scenario's default gains on the same seeds, in a background process. Gestures, "
    "drags and the run so far are not part of it."
)


def _gain_changes(candidate: SimParams, defaults: SimParams) -> list[str]:
    """'k_ω 0.3 (0.25)' for each gain that differs from the defaults, named as its slider."""
    out = []
    for f in dataclasses.fields(candidate.gains):
        a, b = getattr(candidate.gains, f.name), getattr(defaults.gains, f.name)
        if a != b:
            slider = _slider_of(f"gains.{f.name}")
            name = slider.label.partition(" [")[0] if slider else f.name
            out.append(f"{name} {_num(a)} ({_num(b)})")
    return out


def _changed(old: SimParams, new: SimParams, prefix: str = "") -> list[str]:
    """Dotted paths of the fields that differ between two params (nested dataclasses)."""
    out: list[str] = []
    for f in dataclasses.fields(old):
        a, b = getattr(old, f.name), getattr(new, f.name)
        if a == b:
            continue
        if dataclasses.is_dataclass(a) and dataclasses.is_dataclass(b):
            out += _changed(a, b, f"{prefix}{f.name}.")  # type: ignore[arg-type]
        else:
            out.append(prefix + f.name)
    return out


def _num(x: object) -> str:
    if isinstance(x, float):
        return f"{x:.3g}"
    if isinstance(x, tuple):
        return "(" + ", ".join(_num(v) for v in x) + ")"
    return str(getattr(x, "value", x))


UNCONVERGED = "not conv."  # a statistic that is +inf: seeds that had not converged


def _fmt(v: float, scale: float = 1.0, digits: int = 2, beyond: str = UNCONVERGED) -> str:
    """A statistic; `beyond` for +inf (a share of the seeds had not converged by the end)."""
    if math.isinf(v):
        return beyond
    if math.isnan(v):
        return "—"
    return f"{v * scale:.{digits}f}"


_FONT = "font-family:Inter,Helvetica,sans-serif"
_MUTED, _TEXT = "#8795a1", "#e8edf1"
_CAND, _DEF = CANDIDATE_COLOR, DEFAULTS_COLOR  # as the figure
_WARN, _RED, _OK = "#ffb000", "#ff4d4f", "#2fbf71"
_CELL = "text-align:right;white-space:nowrap;vertical-align:top;"


def _rows(
    c: dict[str, float], d: dict[str, float], better: int, worse: int, n: int, duration: float
) -> list:
    """(label, candidate, defaults, which is better: 'c', 'd' or '') rows of the table of
    runs of `duration` s."""

    def pair(key: str, scale=1.0, digits=2, higher_better=False, beyond=UNCONVERGED):
        a, b = c.get(key, math.nan), d.get(key, math.nan)
        shown = _fmt(a, scale, digits, beyond), _fmt(b, scale, digits, beyond)
        best = ""
        if not (math.isnan(a) or math.isnan(b)) and shown[0] != shown[1]:  # a tie as shown
            best = "c" if (a > b) == higher_better else "d"
        return *shown, best

    def section(title: str, name: str, stats: tuple[str, ...], scale=1.0, digits=2, **kw):
        rows.append((f"<b>{title}</b>", "", "", ""))
        for stat in stats:
            rows.append((f"&nbsp;&nbsp;{stat}", *pair(f"{name}_{stat}", scale, digits, **kw)))

    rows: list = []
    section("Range max error after convergence [m]", "range_max_abs_error_m",
            ("p5", "median", "p95", "worst"))  # fmt: skip
    within = pair("within_0.5m_fraction", 100.0, 0, higher_better=True)
    rows.append(("<b>Within r_safe ± 0.5 m</b> [% of seeds]", *within))
    section("RMS range error [m]", "range_rmse_m", ("median", "p95"))
    later = f"&gt; {duration:g}"  # converged after the run's end, if at all: "> 20"
    section("Convergence time [s]", "convergence_time_s", ("median", "p95"), 1.0, 1, beyond=later)
    section("Saturated steps [%]", "thruster_saturation_fraction", ("median", "p95"), 100.0, 1)
    verdict = "c" if better > worse else "d" if worse > better else ""
    rows.append(
        ("<b>Lower max error</b> (same seed)", f"{better} / {n}", f"{worse} / {n}", verdict)
    )

    def unconverged(stats: dict[str, float]) -> str:
        converged = round(stats.get("converged_fraction", 0.0) * n)
        return str(n - converged - round(stats.get("errors", 0.0)))

    rows.append((f"<b>Not converged in {duration:g} s</b>", unconverged(c), unconverged(d), ""))
    rows.append(("<b>Faulted</b>", f"{c['errors']:.0f}", f"{d['errors']:.0f}", ""))
    return rows


def render_outcome(request: EvalRequest, outcome: Outcome, stale: bool) -> tuple[str, str]:
    """(table HTML, figure HTML) of a finished evaluation; dimmed when stale."""
    n = len(request.seeds)
    changes = _gain_changes(request.candidate, request.defaults)
    what = "; ".join(changes) if changes else "the defaults themselves"
    seeds = f"seeds {request.seeds[0]}–{request.seeds[-1]}" if n > 1 else f"seed {request.seeds[0]}"
    cells = []
    for label, a, b, best in _rows(outcome.candidate_stats, outcome.defaults_stats,
                                   outcome.better, outcome.worse, n, request.duration):  # fmt: skip
        style_a = "font-weight:700;color:#fff" if best == "c" else ""
        style_b = "font-weight:700;color:#fff" if best == "d" else ""
        cells.append(
            f"<tr><td style='padding:1px 4px 1px 0;color:#c4ccd3'>{label}</td>"
            f"<td style='{_CELL}padding:1px 4px;{style_a}'>{a}</td>"
            f"<td style='{_CELL}padding:1px 6px 1px 4px;{style_b}'>{b}</td></tr>"
        )
    dim = "opacity:0.45;" if stale else ""
    none_converged = not any(
        stats.get("converged_fraction", 0.0) > 0
        for stats in (outcome.candidate_stats, outcome.defaults_stats)
    )
    warning = _box(
        f"<b>No seed converged in {request.duration:g} s</b> on either side: nothing to "
        "compare. The AUV first closes in on r_safe (about 35 s in the paper scenario); "
        "lengthen Duration.",
        _WARN,
    )
    table = (
        (warning if none_converged else "")
        + f"<div style='{_FONT};font-size:11.5px;color:{_TEXT};{dim}'>"
        f"<div style='color:{_MUTED};margin-bottom:4px'>{html.escape(request.scenario)}, "
        f"{seeds}, {request.duration:g} s each. Session's gains: {html.escape(what)} "
        "(default in brackets).</div>"
        "<table style='width:100%;border-collapse:collapse;font-variant-numeric:tabular-nums'>"
        f"<tr><th></th><th style='text-align:right;color:{_CAND};padding:0 4px'>session</th>"
        f"<th style='text-align:right;color:{_DEF};padding:0 6px 0 4px'>defaults</th></tr>"
        + "".join(cells)
        + "</table></div>"
    )
    figure = (
        f"<div style='{dim}'><img alt='distribution of the range max error' "
        f"src='{outcome.png_data_url}' style='width:100%;border-radius:4px;margin-top:4px'>"
        "</div>"
    )
    return table, figure


def _box(text: str, color: str) -> str:
    return (
        f"<div style='{_FONT};margin:2px 0;padding:5px 8px;border-radius:6px;"
        f"background:{color}1f;border:1px solid {color}88;font-size:12px;color:{_TEXT}'>"
        f"{text}</div>"
    )


def _line(text: str) -> str:
    return f"<div style='{_FONT};font-size:12px;color:#c4ccd3;margin:2px 0'>{text}</div>"


class EvaluationPanel:
    """The Tuning tab's "Evaluate over N seeds" folder of one session.

    The buttons' callbacks (viser's thread pool) only queue a job on the console's
    `Evaluator` (never waiting on it); `refresh` (the session's tick, at the status rate)
    shows the job's progress and result, marks a result stale when the settings it was
    computed for change, and cancels a job in flight when they change (it keeps a result
    that went stale: changing the gains back makes it current again). One lock guards the
    job between the two; GUI writes happen in `refresh` only.
    """

    def __init__(
        self,
        gui: viser.GuiApi,
        params: Callable[[], SimParams],
        scenarios: dict[str, Scenario],
        scenario: Scenario,
        evaluator: Evaluator | None = None,
    ) -> None:
        self._params = params
        self._scenarios = scenarios
        self._scenario = scenario
        self.evaluator = evaluator if evaluator is not None else shared_evaluator()
        self._lock = threading.Lock()
        self.job: Job | None = None
        self.result: tuple[EvalRequest, Outcome] | None = None  # the latest finished one
        self.notice = ""  # an ignored or refused press, shown in the status line
        self._notice_until_done = False  # the notice is about the job in flight
        self._shown: tuple = ()
        self._stale_for: list[str] | None = None  # fields changed since the result
        self._params_seen: SimParams | None = None
        self._key_seen: SimParams | None = None
        bounds = duration_bounds(scenario.params.duration)
        self._duration_hi = bounds.hi
        with gui.add_folder("Evaluate over seeds"):
            gui.add_html(_line(f"<span style='color:{_MUTED}'>{INTRO}</span>"))
            self.seeds = gui.add_slider(
                SEEDS.label, SEEDS.lo, SEEDS.hi, SEEDS.step, SEEDS_DEFAULT, hint=SEEDS.hint
            )
            self.duration = gui.add_slider(
                bounds.label, bounds.lo, bounds.hi, bounds.step, bounds.hi, hint=bounds.hint
            )
            self.evaluate_button = gui.add_button(
                self._button_label(SEEDS_DEFAULT), icon=viser.Icon.CHART_HISTOGRAM
            )
            self.progress = gui.add_progress_bar(0.0, visible=False, animated=True)
            self.cancel_button = gui.add_button(
                "Cancel evaluation", icon=viser.Icon.PLAYER_STOP, color="red", visible=False
            )
            self.status = gui.add_html("")
            self.stale = gui.add_html("")
            self.table = gui.add_html("")
            self.figure = gui.add_html("")
        self.evaluate_button.on_click(lambda _: self.press_evaluate())
        self.cancel_button.on_click(lambda _: self.press_cancel())

    @staticmethod
    def _button_label(n: int) -> str:
        return f"Evaluate over {n} seeds"

    def _seeds(self) -> int:
        n = SEEDS.clamp(self.seeds.value)
        return SEEDS_DEFAULT if n is None else round(n)

    def _duration(self) -> float:
        bounds = duration_bounds(self._duration_hi)
        value = bounds.clamp(self.duration.value)
        return bounds.hi if value is None else value

    # -- callbacks (any thread) ----------------------------------------------------------

    def press_evaluate(self) -> None:
        with self._lock:
            job = self.job
            if job is not None and job.status().in_flight:
                self.notice = (
                    "An evaluation of this session is already "
                    f"{job.status().state.value}: this press was ignored (one at a time; "
                    "Cancel it to start another)."
                )
                self._notice_until_done = True
                return
            params = self._params()
            scenario = self._scenario
            base = self._scenarios.get(scenario.name, scenario)
            request = EvalRequest(
                candidate=params,
                defaults=replace(params, gains=base.params.gains),
                seeds=tuple(range(self._seeds())),
                duration=self._duration(),
                scenario=scenario.name,
            )
            submitted = self.evaluator.submit(request)
            if isinstance(submitted, str):
                self.notice = f"Not started: {html.escape(submitted)}."
                return
            self.job, self.notice, self._notice_until_done = submitted, "", False

    def press_cancel(self) -> None:
        with self._lock:
            if self.job is not None:
                self.job.cancel("cancelled")

    # -- the session's tick ----------------------------------------------------------------

    def refresh(self, session: Session) -> None:
        with self._lock:
            self._scenario = session.scenario
            job = self.job
            if job is not None:
                job.touch()
            self._follow_settings(session.params)
            status = job.status() if job is not None else None
            if status is not None and status.in_flight:
                changed = _changed(evaluated(job.request.candidate), self._key_seen)
                if changed:
                    job.cancel("the settings changed (" + ", ".join(changed[:3]) + ")")
                    status = job.status()
            if self._notice_until_done and not (status is not None and status.in_flight):
                self.notice, self._notice_until_done = "", False
            done = status is not None and status.state is JobState.DONE and status.outcome
            if done and (self.result is None or self.result[1] is not status.outcome):
                self.result = (job.request, status.outcome)
                self._stale_for = None
            self._show(status, session)

    def _follow_settings(self, params: SimParams) -> None:
        """Note the evaluated settings (seed, duration, alarms aside) when they change."""
        if params is self._params_seen:
            return
        self._params_seen = params
        self._key_seen = evaluated(params)

    def _show(self, status: JobStatus | None, session: Session) -> None:
        n = self._seeds()
        duration = duration_bounds(self._duration_hi)
        fields = ((SEEDS, self.seeds, n), (duration, self.duration, self._duration()))
        for bounds, handle, used in fields:  # the field shows the value used, and says why
            if handle.value != used:
                if bounds.clamp(handle.value) != handle.value:  # not merely a rounded count
                    self.notice = html.escape(bounds.refusal(handle.value, f"{used:g}"))
                handle.value = used
        if self.evaluate_button.label != self._button_label(n):
            self.evaluate_button.label = self._button_label(n)
        if duration_bounds(session.scenario.params.duration).hi != self._duration_hi:
            self._set_duration_range(session.scenario.params.duration)
        in_flight = status is not None and status.in_flight
        if self.progress.visible != in_flight:
            self.progress.visible = in_flight
        if self.cancel_button.visible != in_flight:
            self.cancel_button.visible = in_flight
        if in_flight:
            value = round(100 * status.progress, 1)
            if self.progress.value != value:
                self.progress.value = value
        text = self._status_text(status)
        if self.status.content != text:
            self.status.content = text
        self._show_result()

    def _set_duration_range(self, duration: float) -> None:
        """Another scenario: the duration runs up to its duration, and starts there."""
        bounds = duration_bounds(duration)
        self._duration_hi = bounds.hi
        self.duration.max = bounds.hi
        self.duration.value = bounds.hi

    def _status_text(self, status: JobStatus | None) -> str:
        notice = _box(self.notice, _WARN) if self.notice else ""
        if status is None:
            return notice
        request = self.job.request if self.job is not None else None
        n = len(request.seeds) if request else 0
        sides = f"{n} seeds × {request.duration:g} s" if request else ""
        if status.state is JobState.QUEUED:
            ahead = "next in line" if status.place == 1 else f"number {status.place} in line"
            text = _line(f"Waiting ({ahead}: other sessions' evaluations come first)…")
        elif status.state is JobState.RUNNING:
            both = " + the defaults" if status.runs > n else ""
            if status.progress >= 0.999:
                doing = "drawing the figure"
            else:
                doing = f"{100 * status.progress:.0f} % (≈ {math.floor(status.progress * n)} / {n})"
                if status.progress > 0.05:
                    left = status.elapsed_s * (1 - status.progress) / status.progress
                    doing += f", about {left:.0f} s left"
            text = _line(f"Running {sides}{both}: {doing} · {status.elapsed_s:.0f} s")
        elif status.state is JobState.DONE and status.outcome is not None:
            o = status.outcome
            cached = (
                ", defaults from the cache" if o.runs_computed < 2 * n and o.runs_computed else ""
            )
            text = _line(
                f"<span style='color:{_OK}'>Done</span>: {sides} in {status.elapsed_s:.1f} s "
                f"({o.runs_computed} runs simulated{cached}). Stays until the settings change."
            )
        elif status.state is JobState.CANCELLED:
            text = _line(f"Evaluation stopped: {html.escape(status.error)}.")
        else:
            text = _box(f"<b>Evaluation failed.</b> {html.escape(status.error)}", _RED)
        return text + notice

    def _show_result(self) -> None:
        if self.result is None:
            return
        request, outcome = self.result
        stale = _changed(evaluated(request.candidate), self._key_seen)
        shown = (outcome, bool(stale))
        if stale != self._stale_for:
            self._stale_for = stale
            banner = ""
            if stale:
                fields = ", ".join(stale[:4]) + (" …" if len(stale) > 4 else "")
                banner = _box(
                    f"<b>Stale</b>: {html.escape(fields)} changed since this evaluation. "
                    "Press Evaluate for the current settings (or change them back).",
                    _WARN,
                )
            self.stale.content = banner
        if shown != self._shown:
            self._shown = shown
            self.table.content, self.figure.content = render_outcome(request, outcome, bool(stale))

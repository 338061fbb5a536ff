"""Live telemetry plots (uPlot): strip charts of the last PLOT_WINDOW_S of sim time.

The x axis is the age of the data, 60 s ago on the left to now on the right, always the
whole window (`windowed`), so the charts scroll and the viewer never has to guess an x
range. A restart shows its own t = 0 at once (the state the session previews, while
paused too), never the old run's curves or zeros.

Each plot is one `PlotSpec`: log columns in, named series out, and the position modes and
diver trackers it applies to. In another mode, or with another tracker, the plot is
replaced by a line saying so (not a flat zero); back in its mode it draws from the moment
the mode came back, and with its tracker from the moment it was selected. The data are thinned to at
most PLOT_POINTS points, a few kB per plot per update.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import viser
import viser.uplot as uplot

from console.logview import recent_rows
from console.scene import assign
from console.session import Session
from sim.log import COLUMNS as LOG_COLUMNS
from sim.log import POSITION_MODES, Log, fill_row
from sim.params import PositionMode, SimParams, TrackerKind

PLOT_WINDOW_S = 60.0
PLOT_POINTS = 240
R1 = frozenset({PositionMode.FOLLOW})
R2 = frozenset({PositionMode.HOLD, PositionMode.GO_TO})
ALL_MODES = R1 | R2
ALL_TRACKERS = frozenset(TrackerKind)

Rows = dict[str, np.ndarray]


@dataclass(frozen=True)
class PlotSpec:
    title: str
    columns: tuple[str, ...]  # log columns read (t is always first)
    series: tuple[tuple[str, str, float], ...]  # (label, colour, width) of each y series
    values: Callable[[Rows, SimParams], tuple[np.ndarray, ...]]
    modes: frozenset[PositionMode] = ALL_MODES  # the position modes it applies to
    trackers: frozenset[TrackerKind] = ALL_TRACKERS  # the diver trackers (filter.kind) too
    off_note: str = ""  # shown instead of the plot while it does not apply

    def applies(self, mode: PositionMode, p: SimParams) -> bool:
        return mode in self.modes and p.filter.kind in self.trackers


def _norm(rows: Rows, *names: str) -> np.ndarray:
    return np.sqrt(sum(rows[n] ** 2 for n in names))


def _range(rows: Rows, p: SimParams) -> tuple[np.ndarray, ...]:
    return rows["range"], np.full_like(rows["range"], p.guidance.r_safe)


def _to_goal(rows: Rows, p: SimParams) -> tuple[np.ndarray, ...]:
    """Distance from the AUV to the R2 goal (logged as p_d_site in R2)."""
    return (np.sqrt(sum((rows[a] - rows[f"p_d_site_{a}"]) ** 2 for a in ("x", "y", "z"))),)


def _diver_error(rows: Rows, p: SimParams) -> tuple[np.ndarray, ...]:
    e_n = rows["diver_hat_x"] - rows["diver_x"]
    e_e = rows["diver_hat_y"] - rows["diver_y"]
    sigma = np.sqrt(np.maximum(rows["diver_var_x"], rows["diver_var_y"]))
    return e_n, e_e, 3 * sigma, -3 * sigma


def _current_error(rows: Rows, p: SimParams) -> tuple[np.ndarray, ...]:
    d = {a: rows[f"current_hat_{a}"] - rows[f"current_{a}"] for a in "xyz"}
    return (_norm(d, "x", "y", "z"),)


PLOTS: tuple[PlotSpec, ...] = (
    PlotSpec(
        "Range to diver [m]",
        ("range",),
        (("range", "#2bb3c0", 2.0), ("r_safe", "#ffd60a", 1.5)),
        _range,
    ),
    PlotSpec(
        "Distance to the R2 goal [m]",
        ("x", "y", "z", "p_d_site_x", "p_d_site_y", "p_d_site_z"),
        (("to goal", "#3cc8ff", 2.0),),
        _to_goal,
        modes=R2,
        off_note="Distance to the R2 goal: only in R2 (Stay here, Go to site).",
    ),
    PlotSpec(
        "Path error |e_p| [m]",
        ("e_p_x", "e_p_y", "e_p_z"),
        (("|e_p|", "#ffb000", 2.0),),
        lambda r, p: (_norm(r, "e_p_x", "e_p_y", "e_p_z"),),
        modes=R1,
        off_note="Path error |e_p|: only in R1, where the AUV follows the path around "
        "the diver (eq. 13). In R2 see the distance to the goal.",
    ),
    PlotSpec(
        "γ − γ_d [rad]",
        ("gamma_tilde",),
        (("γ̃", "#966eff", 2.0),),
        lambda r, p: (r["gamma_tilde"],),
        modes=R1,
        off_note="γ − γ_d: only in R1, where γ moves along the path around the diver.",
    ),
    PlotSpec(
        "Attitude error [°]",
        ("attitude_error",),
        (("|R_e|", "#ff5a5f", 2.0),),
        lambda r, p: (np.degrees(r["attitude_error"]),),
    ),
    PlotSpec(
        "Current estimate error [m/s]",
        tuple(f"current{h}_{a}" for h in ("", "_hat") for a in "xyz"),
        (("|V̂_c − V_c|", "#ff8c28", 2.0),),
        _current_error,
    ),
    PlotSpec(
        "Diver estimate error [m] ±3σ",
        ("diver_x", "diver_y", "diver_hat_x", "diver_hat_y", "diver_var_x", "diver_var_y"),
        (
            ("north", "#f4f6f8", 1.5),
            ("east", "#3cc8ff", 1.5),
            ("+3σ", "rgba(43,179,192,0.8)", 1.0),
            ("−3σ", "rgba(43,179,192,0.8)", 1.0),
        ),
        _diver_error,  # lines, not a filled band: it would close across the value-less edge
    ),
    PlotSpec(
        "IMM manoeuvre probability [–]",
        ("manoeuvre_probability",),
        (("μ manoeuvre", "#ff5a5f", 2.0),),
        lambda r, p: (r["manoeuvre_probability"],),
        trackers=frozenset({TrackerKind.IMM}),
        off_note="IMM manoeuvre probability: only with the imm tracker (Tuning tab, Diver "
        "tracker).",
    ),
    PlotSpec(
        "Adaptive R: σ estimate [m]",
        ("r_sigma",),
        (("R̂ σ", "#7ee081", 2.0),),
        lambda r, p: (r["r_sigma"],),
        trackers=frozenset({TrackerKind.ADAPTIVE}),
        off_note="Adaptive R σ estimate: only with the adaptive tracker (Tuning tab, Diver "
        "tracker).",
    ),
)


def windowed(
    t: np.ndarray, now: float, ys: tuple[np.ndarray, ...], nudge: bool
) -> tuple[np.ndarray, ...]:
    """The data a plot is sent, newest first: the age of each row (now - t, s; the x scale
    runs right to left, so now is at the right) and its values, then a point with no values
    at the window's far edge, PLOT_WINDOW_S, moved by 1e-12 s on every other update.

    viser 1.1.1 mounts a uPlot at width 0; if a data update lands in the same browser frame
    as its first resize, uPlot 1.6.32's redraw() drops the axis layout that setSize()
    queued, and the axes come back only when a scale changes (the range plot's y range holds
    for a minute). viser sets an auto x scale to the data's span on each update: the moving
    edge makes every update lay the axes out again. A value-less point is a NaN, which uPlot
    skips in its y range only after the first point: hence newest first and the edge last.
    """
    edge = PLOT_WINDOW_S + (1e-12 if nudge else 0.0)
    return (_newest_first(now - t, edge), *(_newest_first(y, np.nan) for y in ys))


def _newest_first(column: np.ndarray, last: float) -> np.ndarray:
    """column reversed, then `last` (np.append's result at half its cost)."""
    out = np.empty(len(column) + 1)
    out[:-1] = column[::-1]
    out[-1] = last
    return out


def plotted(handle: viser.GuiUplotHandle) -> tuple[np.ndarray, ...]:
    """What a plot shows, oldest first: (t - now, values...) without the window's edge."""
    ages, *ys = (column[:-1][::-1] for column in handle.data)
    return (-ages, *ys)


COLUMNS = ("t", "position_mode", *sorted({name for spec in PLOTS for name in spec.columns}))
_MODE_CODES = {mode: float(POSITION_MODES.index(mode)) for mode in PositionMode}


def _axis(space_px: int, size_px: int, **label) -> uplot.Axis:
    """An axis with a tick at least every `space_px` pixels and `size_px` for its labels."""
    return uplot.Axis(
        stroke="#9aa7b0",
        space=space_px,
        size=size_px,
        grid=uplot.Axis_Grid(stroke="rgba(255,255,255,0.08)"),
        ticks=uplot.Axis_Ticks(stroke="rgba(255,255,255,0.15)"),
        **label,
    )


# The x axis says what its numbers are. uPlot's tick labels show 3 decimals at most, so the
# y steps are uPlot's own (1, 2, 2.5, 5 times a power of ten) but none finer than those 3
# decimals show: a step of 0.0005 labelled "0.012, 0.011, 0.011, 0.01" (review); ticks at
# least 20 px apart.
Y_STEPS = tuple(
    step
    for step in (m * 10.0**e for e in range(-3, 7) for m in (1.0, 2.0, 2.5, 5.0))
    if round(step, 3) == round(step, 9)
)
AXES = (
    _axis(40, 26, label="s ago", labelSize=14, labelGap=0, labelFont="11px sans-serif"),
    _axis(20, 54, incrs=Y_STEPS),  # room for "0.575" (γ − γ_d)
)


def _options(spec: PlotSpec) -> dict:
    series = (
        uplot.Series(label="s ago"),
        *(
            uplot.Series(label=label, stroke=color, width=width)
            for label, color, width in spec.series
        ),
    )
    return {
        "series": series,
        "scales": {
            "x": uplot.Scale(time=False, auto=True, dir=-1),  # ages; the edge in the data
            "y": uplot.Scale(auto=True),
        },
        "axes": AXES,
        "padding": (12, 24, 0, 0),  # viser's, with room for the top tick label
        "legend": uplot.Legend(live=False),  # names only: no "--" values without a cursor
        "title": spec.title,
    }


def since_mode(rows: Rows, modes: frozenset[PositionMode]) -> slice:
    """The trailing rows whose position mode is in `modes` (none if the last row's is
    not): a plot draws its mode's latest stretch, never across another mode."""
    codes = rows["position_mode"]
    inside = np.zeros(len(codes), bool)
    for mode in modes:
        inside |= codes == _MODE_CODES[mode]
    outside = np.flatnonzero(~inside)
    return slice(int(outside[-1]) + 1 if len(outside) else 0, len(codes))


class TelemetryPlots:
    def __init__(self, gui: viser.GuiApi, session: Session) -> None:
        """The plots, drawing the session's state at once (uPlot lays out no axes for
        a plot created without x data)."""
        self.handles: list[viser.GuiUplotHandle] = []
        self.notes: list[viser.GuiHtmlHandle] = []  # shown in a plot's place off its mode
        self._nudge = False  # toggled on each update with new rows (windowed)
        self._drawn_at = np.nan  # the last row's time at the last update
        first = _rows(_preview_row(session))
        mode = session.state.guidance.position_mode
        for spec in PLOTS:
            applies = spec.applies(mode, session.params)
            self.notes.append(gui.add_html(_note(spec.off_note), visible=not applies))
            values = spec.values(first, session.params)
            data = windowed(first["t"], first["t"][-1], values, nudge=False)
            handle = gui.add_uplot(data, aspect=2.4, **_options(spec))
            if not applies:
                handle.visible = False
            self.handles.append(handle)

    def update(self, session: Session) -> None:
        """Redraw every plot from the recent rows of the log (or, before the first logged
        row, from the state the session shows)."""
        table = recent_rows(session.log, COLUMNS, PLOT_WINDOW_S, PLOT_POINTS)
        if len(table) == 0 and session.outputs is not None:
            table = _preview_row(session)
        mode = session.state.guidance.position_mode
        self._draw(table, mode, session.params, session.param_history)

    def show_history(
        self,
        log: Log,
        mode: PositionMode,
        params: SimParams,
        param_changes: Sequence[tuple[float, SimParams]],
    ) -> None:
        """Redraw every plot up to the last row of `log` (a replayed moment), in `mode`."""
        table = recent_rows(log, COLUMNS, PLOT_WINDOW_S, PLOT_POINTS)
        self._draw(table, mode, params, param_changes)

    def _draw(
        self,
        table: np.ndarray,
        mode: PositionMode,
        params: SimParams,
        param_changes: Sequence[tuple[float, SimParams]],
    ) -> None:
        rows = _rows(table)
        now = rows["t"][-1] if len(table) else -np.inf
        if now != self._drawn_at:  # paused: the same data, nothing sent
            self._nudge, self._drawn_at = not self._nudge, now
        since = tracker_selected_at(param_changes, now)  # a tracker plot draws from there
        stretches: dict[frozenset[PositionMode], slice] = {}  # by the plots' modes
        for spec, handle, note in zip(PLOTS, self.handles, self.notes, strict=True):
            applies = spec.applies(mode, params)
            if handle.visible != applies:
                handle.visible, note.visible = applies, not applies
            if applies and len(table):
                if spec.modes not in stretches:
                    stretches[spec.modes] = since_mode(rows, spec.modes)
                shown = stretches[spec.modes]
                if spec.trackers != ALL_TRACKERS:  # the rows logged after `since`
                    after = int(np.searchsorted(rows["t"], since, side="right"))
                    shown = slice(max(shown.start, after), shown.stop)
                part = {name: rows[name][shown] for name in ("t", *spec.columns)}
                data = windowed(part["t"], now, spec.values(part, params), self._nudge)
                assign(handle, "data", data)  # not sent if unchanged (e.g. paused)


def tracker_selected_at(param_changes: Sequence[tuple[float, SimParams]], now: float) -> float:
    """When the diver tracker run at `now` was selected: the time of the change to it (rows
    logged after it ran it), or -inf if the run started with it."""
    selected_at, kind = -np.inf, None
    for t, params in param_changes:
        if t >= now:
            break
        if params.filter.kind != kind:
            selected_at = t if kind is not None else -np.inf
            kind = params.filter.kind
    return selected_at


def _rows(table: np.ndarray) -> Rows:
    return {name: table[:, i] for i, name in enumerate(COLUMNS)}


def _note(text: str) -> str:
    return (
        "<div style='font-family:Inter,Helvetica,sans-serif;font-size:12px;color:#8795a1;"
        "margin:4px 2px 8px;padding:8px;border:1px dashed #3a4650;border-radius:6px'>"
        f"{text}</div>"
    )


_PREVIEW_INDEX = [LOG_COLUMNS.index(name) for name in COLUMNS]


PREVIEW_SPAN_S = 0.1  # the preview is drawn as a short flat stretch ending at now


def _preview_row(session: Session) -> np.ndarray:
    """(2, len(COLUMNS)): the session's outputs as a log row (a restart, before any step;
    zeros if the state cannot be stepped, which the first real step reports), twice:
    uPlot lays out no axes for a plot whose x values are all equal."""
    row = np.zeros(len(LOG_COLUMNS))
    if session.outputs is not None:
        fill_row(session.outputs, row)
    rows = np.repeat(row[_PREVIEW_INDEX][None, :], 2, axis=0)
    rows[0, 0] -= PREVIEW_SPAN_S
    return rows

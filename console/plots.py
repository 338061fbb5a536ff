"""Live telemetry plots (uPlot): strip charts of the last PLOT_WINDOW_S of sim time.

The x axis is time relative to now, on a fixed range, so the charts scroll and the
viewer never has to guess an x range.

Each plot is one `PlotSpec`: log columns in, named series out. The data are thinned to
at most PLOT_POINTS points a few kB per plot per update.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import viser
import viser.uplot as uplot

from console.logview import recent_rows
from sim.log import Log
from sim.params import SimParams

PLOT_WINDOW_S = 60.0
PLOT_POINTS = 240

Rows = dict[str, np.ndarray]


@dataclass(frozen=True)
class PlotSpec:
    title: str
    columns: tuple[str, ...]  # log columns read (t is always first)
    series: tuple[tuple[str, str, float], ...]  # (label, colour, width) of each y series
    values: Callable[[Rows, SimParams], tuple[np.ndarray, ...]]
    band: tuple[int, int] | None = None  # y series indices (from 1) filled between


def _norm(rows: Rows, *names: str) -> np.ndarray:
    return np.sqrt(sum(rows[n] ** 2 for n in names))


def _range(rows: Rows, p: SimParams) -> tuple[np.ndarray, ...]:
    return rows["range"], np.full_like(rows["range"], p.guidance.r_safe)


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
        "Path error |e_p| [m]",
        ("e_p_x", "e_p_y", "e_p_z"),
        (("|e_p|", "#ffb000", 2.0),),
        lambda r, p: (_norm(r, "e_p_x", "e_p_y", "e_p_z"),),
    ),
    PlotSpec(
        "γ − γ_d [rad]",
        ("gamma_tilde",),
        (("γ̃", "#966eff", 2.0),),
        lambda r, p: (r["gamma_tilde"],),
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
        _diver_error,
        band=(3, 4),
    ),
)


COLUMNS = ("t", *sorted({name for spec in PLOTS for name in spec.columns}))


def _axis(space_px: int) -> uplot.Axis:
    """An axis with a tick at least every `space_px` pixels (small plots need them dense)."""
    return uplot.Axis(
        stroke="#9aa7b0",
        space=space_px,
        grid=uplot.Axis_Grid(stroke="rgba(255,255,255,0.08)"),
        ticks=uplot.Axis_Ticks(stroke="rgba(255,255,255,0.15)"),
    )


def _options(spec: PlotSpec) -> dict:
    series = (
        uplot.Series(label="t − now [s]"),
        *(
            uplot.Series(label=label, stroke=color, width=width)
            for label, color, width in spec.series
        ),
    )
    bands = None
    if spec.band is not None:
        bands = (uplot.Band(series=spec.band, fill="rgba(43,179,192,0.15)"),)
    return {
        "series": series,
        "bands": bands,
        "scales": {
            "x": uplot.Scale(time=False, auto=False, range=(-PLOT_WINDOW_S, 0.0)),
            "y": uplot.Scale(auto=True),
        },
        "axes": (_axis(40), _axis(16)),
        "legend": uplot.Legend(live=False),  # names only: no "--" values without a cursor
        "title": spec.title,
    }


class TelemetryPlots:
    def __init__(self, gui: viser.GuiApi) -> None:
        t0 = np.array([-PLOT_WINDOW_S, 0.0])
        self.blank = [(t0, *(np.zeros(2),) * len(spec.series)) for spec in PLOTS]
        self.handles = [
            gui.add_uplot(data, aspect=2.4, **_options(spec))
            for data, spec in zip(self.blank, PLOTS, strict=True)
        ]
        self.showing_blank = True

    def update(self, log: Log, params: SimParams) -> None:
        """Redraw every plot from the recent rows of the log."""
        table = recent_rows(log, COLUMNS, PLOT_WINDOW_S, PLOT_POINTS)
        if len(table) == 0:  # a restart: no curves of the previous run
            if not self.showing_blank:
                for handle, data in zip(self.handles, self.blank, strict=True):
                    handle.data = data
                self.showing_blank = True
            return
        self.showing_blank = False
        rows = {name: table[:, i] for i, name in enumerate(COLUMNS)}
        for spec, handle in zip(PLOTS, self.handles, strict=True):
            handle.data = (rows["t"] - rows["t"][-1], *spec.values(rows, params))

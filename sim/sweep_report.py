"""Summaries of a sweep: per-configuration statistics, summary.csv, sweep.png, a table.

`summary_statistics(results)` is the reduction of one configuration's runs that
`auv-sim sweep` writes to summary.csv, and what `auv-sim tune` or the console can call on
the results of `sim.sweep.evaluate` for one gain set.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from sim.log import write_atomic

if TYPE_CHECKING:
    from sim.sweep import Result, Sweep

BAND_M = 0.5  # the paper's r_safe +- 0.5 m
RANGE_ERROR = "range_max_abs_error_m"
STATISTICS = ("median", "p5", "p95", "worst")


def _percentile(ordered: list[float], q: float) -> float:
    """Linear-interpolated percentile of sorted values that may end in +inf."""
    h = (len(ordered) - 1) * q / 100.0
    i = math.floor(h)
    fraction = h - i
    if fraction == 0.0:
        return ordered[i]
    a, b = ordered[i], ordered[i + 1]
    return math.inf if math.isinf(b) else a + (b - a) * fraction


def _worst(name: str, values: list[float], r_safes: list[float]) -> float:
    if name == "range_mean_m":  # the mean range farthest from r_safe
        return max(zip(values, r_safes, strict=True), key=lambda vr: abs(vr[0] - vr[1]))[0]
    return max(values)


def within_band(result: Result, band_m: float = BAND_M) -> bool:
    """A run that converged and then kept |range - r_safe| <= band_m at every sample."""
    if isinstance(result, str):
        return False
    error = result.get(RANGE_ERROR, math.nan)
    return math.isfinite(result.get("convergence_time_s", math.nan)) and error <= band_m


def summary_statistics(results: Sequence[Result], band_m: float = BAND_M) -> dict[str, float]:
    """One configuration's runs (metrics dicts, or error strings of faulted runs) reduced to:

    - `runs`, `errors` (faulted runs);
    - `converged_fraction`: runs whose range came within 0.25 m of r_safe, over all runs;
    - `within_0.5m_fraction`: runs that converged and then kept the range within
      r_safe +- band_m (range_max_abs_error_m <= band_m), over all runs (a faulted run
      counts as outside);
    - for each metric `m`: `m_median`, `m_p5`, `m_p95` (linear percentiles) and `m_worst`
      (the largest value, since the metrics are errors, times and fractions; for
      range_mean_m the value farthest from r_safe), over the runs that did not fault.
      A figure that is undefined for a run (nan: a convergence that never came, and the
      figures taken after convergence) counts as +inf, the worst: `m_worst` is inf if any
      run never converged, `m_p95` if more than 5 % did, `m_median` if more than half did.
      A statistic with no run to take it from is nan.
    """
    good = [r for r in results if not isinstance(r, str)]
    n = len(results)
    out: dict[str, float] = {
        "runs": float(n),
        "errors": float(n - len(good)),
        "converged_fraction": (
            sum(math.isfinite(r.get("convergence_time_s", math.nan)) for r in good) / n
            if n
            else math.nan
        ),
        "within_0.5m_fraction" if band_m == BAND_M else f"within_{band_m:g}m_fraction": (
            sum(within_band(r, band_m) for r in good) / n if n else math.nan
        ),
    }
    names = list(good[0]) if good else []
    for name in names:
        pairs = [(r.get(name, math.nan), r.get("r_safe_m", math.nan)) for r in good]
        pairs = [(math.inf if math.isnan(v) else v, rs) for v, rs in pairs]  # never converged
        values = sorted(v for v, _ in pairs)
        if not values:
            out.update({f"{name}_{s}": math.nan for s in STATISTICS})
            continue
        out[f"{name}_median"] = _percentile(values, 50)
        out[f"{name}_p5"] = _percentile(values, 5)
        out[f"{name}_p95"] = _percentile(values, 95)
        out[f"{name}_worst"] = _worst(name, [v for v, _ in pairs], [rs for _, rs in pairs])
    return out


def summary_columns(metric_names: Sequence[str]) -> list[str]:
    fixed = ["runs", "errors", "converged_fraction", "within_0.5m_fraction"]
    return fixed + [f"{m}_{s}" for m in metric_names for s in STATISTICS]


def _fmt(v: float) -> str:
    if isinstance(v, float) and v.is_integer() and abs(v) < 1e15:
        return str(int(v))
    return repr(float(v))


def write_summary(path: Path, sweep: Sweep, results: dict[int, list[Result]]) -> None:
    """summary.csv: one row per configuration (its id, the swept values, the statistics)."""
    from sim.sweep import metric_names

    columns = summary_columns(metric_names())
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(["config", *sweep.columns, *columns])
    for config in sweep.configs:
        stats = summary_statistics(results.get(config.id, []))
        cells = [_fmt(stats.get(c, math.nan)) for c in columns]
        writer.writerow([str(config.id), *sweep.cells(config), *cells])
    write_atomic(path, buffer.getvalue().encode())


def metric_value(stats: dict[str, float], metric: str) -> float:
    """What the heat map and the table show for `metric`: a fraction as is, else its median."""
    return stats.get(metric, stats.get(f"{metric}_median", math.nan))


def rank_key(stats: dict[str, float], metric: str) -> tuple:
    """The order of "best" configurations: by a fraction metric as is (it already counts a
    run that faulted or never converged as a failure); by another metric, the configurations
    whose runs all converged first (then by converged_fraction, highest first), and within
    each, by the metric's median (a run that never converged counts as +inf in it)."""
    v = metric_value(stats, metric)
    if _higher_is_better(metric):
        return (math.isnan(v), -v)
    converged = stats.get("converged_fraction", math.nan)
    converged = -1.0 if math.isnan(converged) else converged
    return (math.isnan(v), -converged, v)


def print_table(sweep: Sweep, results: dict[int, list[Result]], limit: int = 20) -> None:
    """The configurations on stdout, best first (`rank_key`) when there are more than
    `limit`, else all in their order."""
    metric = sweep.metric
    rows = []
    for config in sweep.configs:
        stats = summary_statistics(results.get(config.id, []))
        rows.append((config, stats))
    if len(rows) > limit:
        rows = sorted(rows, key=lambda row: rank_key(row[1], metric))[:limit]
        print(f"\n  the {limit} best of {len(sweep.configs)} configurations by {metric}:")
    shown = metric if metric.endswith("_fraction") else f"{metric} median/p95/worst"
    print(f"\n  {'config':>6s} {'runs':>5s} {'errors':>6s} {'converged':>9s} "
          f"{'within 0.5 m':>12s}  {shown}")  # fmt: skip
    for config, stats in rows:
        if metric.endswith("_fraction") and metric in stats:
            figures = f"{stats[metric]:.3f}"
        else:
            figures = "/".join(
                f"{stats.get(f'{metric}_{s}', math.nan):.3f}" for s in ("median", "p95", "worst")
            )
        print(
            f"  {config.id:6d} {stats['runs']:5.0f} {stats['errors']:6.0f} "
            f"{stats['converged_fraction']:9.3f} "
            f"{stats['within_0.5m_fraction']:12.3f}  {figures}   {config.label}"
        )


def _higher_is_better(metric: str) -> bool:
    return metric in ("within_0.5m_fraction", "converged_fraction")


def range_errors(results: Sequence[Result]) -> np.ndarray:
    """Range max error per run; inf for a run that faulted or never converged."""
    values = [
        math.inf
        if isinstance(r, str) or not math.isfinite(r.get(RANGE_ERROR, math.nan))
        else r[RANGE_ERROR]
        for r in results
    ]
    return np.asarray(values, dtype=float)


def write_figure(path: Path, sweep: Sweep, results: dict[int, list[Result]]) -> None:
    """sweep.png: the range max error per configuration (box plot), its CDF per
    configuration, and, for a 2-D grid, a heat map of the sweep's metric (for a 1-D grid its
    median and p5-p95 against the axis; for random draws, each run against each drawn
    scalar)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [_box, _cdf, _within, *_axis_panels(sweep)]
    rows = math.ceil(len(panels) / 2)
    fig, axes = plt.subplots(rows, 2, figsize=(13, 4.6 * rows), squeeze=False,
                             constrained_layout=True)  # fmt: skip
    n_runs = sum(len(v) for v in results.values())
    fig.suptitle(f"{sweep.name}: {len(sweep.configs)} configuration(s), {n_runs} runs")
    for ax, panel in zip(axes.flat, panels, strict=False):
        panel(ax, sweep, results)
    for ax in list(axes.flat)[len(panels) :]:
        ax.set_visible(False)
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=110)
    plt.close(fig)
    write_atomic(path, buffer.getvalue())


def _edge_marks(ax, xs: Sequence[float], counts: Sequence[int]) -> None:
    """Runs that cannot be drawn (faulted, never converged): a red 'x' at the top edge of
    the panel above each x, with their count."""
    from matplotlib.transforms import blended_transform_factory

    edge = blended_transform_factory(ax.transData, ax.transAxes)
    for x, k in zip(xs, counts, strict=True):
        if k:  # just above the frame: never on the data
            mark = ax.text(x, 1.005, f"×{k}", transform=edge, ha="center", va="bottom",
                           color="tab:red", fontsize=7, clip_on=False)  # fmt: skip
            mark.set_in_layout(False)  # the title's pad leaves room for it


NOT_DRAWN = "red ×n: runs faulted or never converged, not drawn"


def _config_ticks(ax, sweep: Sweep, configs, positions) -> None:
    """Tick labels: the id and the swept values of each configuration when few, else ids."""
    few = len(configs) <= 12 and 0 < len(sweep.axes) <= 3
    if few:
        labels = ["\n".join([str(c.id), *(_short(v) for v in c.values.values())])
                  for c in configs]  # fmt: skip
    else:
        labels = [str(c.id) for c in configs]
    ax.set_xticks(list(positions), labels, rotation=90 if len(configs) > 15 else 0,
                  fontsize=8 if few else None)  # fmt: skip
    what = "configuration" + (" (first 40)" if len(sweep.configs) > 40 else "")
    if few:
        what += ": id, " + ", ".join(a.path for a in sweep.axes)
    ax.set_xlabel(what)


def _short(v) -> str:
    if isinstance(v, float):
        return f"{v:.3g}"
    if isinstance(v, tuple | list):
        return "[" + ", ".join(_short(x) for x in v) + "]"
    return str(v)


def _box(ax, sweep: Sweep, results: dict[int, list[Result]]) -> None:
    configs = sweep.configs[:40]
    data = [range_errors(results.get(c.id, [])) for c in configs]
    missing = [int(np.sum(~np.isfinite(d))) for d in data]
    data = [d[np.isfinite(d)] for d in data]
    ax.boxplot([d if d.size else [np.nan] for d in data], whis=(5, 95), showfliers=True)
    _edge_marks(ax, range(1, len(configs) + 1), missing)
    _config_ticks(ax, sweep, configs, range(1, len(configs) + 1))
    ax.axhline(BAND_M, color="g", ls="--", lw=1)
    ax.set_ylabel("range max |error| after convergence, m (green: 0.5 m)")
    title = "Range max |error| per configuration (whiskers p5-p95 of the drawn runs)"
    marks = any(missing)  # their counts sit above the frame: the title above them
    ax.set_title(title + ("\n" + NOT_DRAWN if marks else ""), fontsize=10, pad=14 if marks else 6)


def _within(ax, sweep: Sweep, results: dict[int, list[Result]]) -> None:
    configs = sweep.configs[:40]
    fractions = [summary_statistics(results.get(c.id, []))["within_0.5m_fraction"]
                 for c in configs]  # fmt: skip
    ax.bar(range(len(configs)), fractions, color="tab:green")
    _config_ticks(ax, sweep, configs, range(len(configs)))
    ax.set_ylim(0, 1.0)
    ax.set_ylabel("fraction of runs")
    ax.set_title("Converged and then within r_safe ± 0.5 m")


CDF_LINES = 12  # configurations drawn one CDF each; beyond, all runs pooled


def _ecdf(ax, errors: np.ndarray, **style) -> None:
    """Empirical CDF; an infinite value (faulted, never converged) is never reached."""
    errors = np.sort(errors)
    finite = errors[np.isfinite(errors)]
    if finite.size:
        x = np.concatenate(([finite[0]], finite))
        y = np.arange(finite.size + 1) / errors.size  # from 0 at the first value
        ax.step(x, y, where="post", **style)


def _cdf(ax, sweep: Sweep, results: dict[int, list[Result]]) -> None:
    configs = sweep.configs
    if len(configs) <= CDF_LINES:
        cmap = matplotlib_cmap()
        for i, config in enumerate(configs):
            _ecdf(ax, range_errors(results.get(config.id, [])), lw=1.2,
                  color=cmap(i / max(len(configs) - 1, 1)),
                  label=f"{config.id}: {config.label}")  # fmt: skip
        ax.set_title("CDF per configuration (faulted or never converged: never reached)")
    else:
        per_config = [range_errors(results.get(c.id, [])) for c in configs]
        pooled = np.concatenate([e for e in per_config if e.size] or [np.empty(0)])
        worst = np.asarray([e.max() for e in per_config if e.size])
        _ecdf(ax, pooled, color="k", lw=1.5, label="all runs")
        _ecdf(ax, worst, color="tab:red", lw=1.2, label="worst seed of each configuration")
        ax.set_title(
            f"CDF over {len(configs)} configurations (faulted, unconverged: never reached)"
        )
    ax.axvline(BAND_M, color="g", ls="--", lw=1)
    ax.set_xlabel("range max |error| after convergence, m")
    ax.set_ylabel("fraction")
    ax.set_ylim(0, 1.02)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7, loc="lower right")


def matplotlib_cmap(name: str = "viridis"):
    import matplotlib

    return matplotlib.colormaps[name].copy()


def _scalar_grid_axes(sweep: Sweep):
    return [
        a
        for a in sweep.grid_axes
        if not a.width and all(isinstance(v, int | float) for v in a.values)
    ]


def _axis_panels(sweep: Sweep) -> list:
    random_axes = [a for a in sweep.axes if a.kind == "random"]
    grid = _scalar_grid_axes(sweep)
    if not random_axes and len(grid) == 2 and len(sweep.grid_axes) == 2:
        return [_heatmap]
    if not random_axes and len(grid) == 1 and len(sweep.grid_axes) == 1:
        return [_scan]
    scalars = [(a, i) for a in random_axes for i in (range(a.width) if a.width else [None])]
    scalars = [(a, i) for a, i in scalars if _numeric(a, i)]
    return [_scatter_panel(a, i) for a, i in scalars[:4]]


def _numeric(axis, index) -> bool:
    values = [v[index] if index is not None else v for v in axis.values]
    return all(isinstance(v, int | float) for v in values) and len(set(values)) > 1


def _heatmap(ax, sweep: Sweep, results: dict[int, list[Result]]) -> None:
    ax_x, ax_y = _scalar_grid_axes(sweep)
    xs, ys = list(ax_x.values), list(ax_y.values)
    grid = np.full((len(ys), len(xs)), np.nan)
    for config in sweep.configs:
        stats = summary_statistics(results.get(config.id, []))
        i, j = ys.index(config.values[ax_y.path]), xs.index(config.values[ax_x.path])
        grid[i, j] = metric_value(stats, sweep.metric)
    cmap = matplotlib_cmap("viridis" if _higher_is_better(sweep.metric) else "viridis_r")
    cmap = cmap.with_extremes(bad="lightgrey")  # yellow is good; grey: inf or no run
    image = ax.imshow(np.where(np.isfinite(grid), grid, np.nan), origin="lower",
                      aspect="auto", cmap=cmap)  # fmt: skip
    what = sweep.metric if sweep.metric.endswith("_fraction") else f"{sweep.metric}, median"
    ax.figure.colorbar(image, ax=ax, label=what)
    ax.set_xticks(range(len(xs)), [f"{v:g}" for v in xs])
    ax.set_yticks(range(len(ys)), [f"{v:g}" for v in ys])
    ax.set_xlabel(ax_x.path)
    ax.set_ylabel(ax_y.path)
    for (i, j), v in np.ndenumerate(grid):
        if math.isfinite(v):
            light = image.cmap(image.norm(v))[:3]
            color = "k" if sum(light) > 1.5 else "w"
            ax.text(j, i, f"{v:.3g}", ha="center", va="center", color=color, fontsize=9)
        elif math.isinf(v):
            ax.text(j, i, "inf\n(unconverged)", ha="center", va="center", color="tab:red",
                    fontsize=8)  # fmt: skip
    ax.set_title(f"{what} over the seeds")


def _scan(ax, sweep: Sweep, results: dict[int, list[Result]]) -> None:
    (axis,) = _scalar_grid_axes(sweep)
    x, mid, lo, hi = [], [], [], []
    for config in sweep.configs:
        stats = summary_statistics(results.get(config.id, []))
        x.append(config.values[axis.path])
        mid.append(metric_value(stats, sweep.metric))
        lo.append(stats.get(f"{sweep.metric}_p5", math.nan))
        hi.append(stats.get(f"{sweep.metric}_p95", math.nan))

    def drawn(values: list[float]) -> list[float]:
        return [v if math.isfinite(v) else math.nan for v in values]

    ax.plot(x, drawn(mid), "o-",
            label="median" if not sweep.metric.endswith("_fraction") else None)  # fmt: skip
    if not all(math.isnan(v) for v in lo):
        ax.fill_between(x, drawn(lo), drawn(hi), alpha=0.2, label="p5 - p95")
    if not sweep.metric.endswith("_fraction"):
        counts = [
            sum(isinstance(r, str) or not math.isfinite(r.get(sweep.metric, math.nan))
                for r in results.get(c.id, []))
            for c in sweep.configs
        ]  # fmt: skip
        _edge_marks(ax, x, counts)
        marks = any(counts)
        if len(set(x)) > 1:  # every configuration's place, drawn or not
            span = max(x) - min(x)
            ax.set_xlim(min(x) - 0.05 * span, max(x) + 0.05 * span)
    else:
        marks = False
        ax.set_ylim(0, 1.0)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7, loc="best")
    ax.set_xlabel(axis.path)
    ax.set_ylabel(sweep.metric)
    title = f"{sweep.metric} over the seeds"
    ax.set_title(title + ("\n" + NOT_DRAWN if marks else ""), fontsize=10, pad=14 if marks else 6)


def _scatter_panel(axis, index):
    def panel(ax, sweep: Sweep, results: dict[int, list[Result]]) -> None:
        metric = sweep.metric if not sweep.metric.endswith("_fraction") else RANGE_ERROR
        from matplotlib.transforms import blended_transform_factory

        xs, ys, lost = [], [], []
        for config in sweep.configs:
            value = config.values[axis.path]
            x = value[index] if index is not None else value
            for r in results.get(config.id, []):
                y = math.nan if isinstance(r, str) else r.get(metric, math.nan)
                if math.isfinite(y):
                    xs.append(x)
                    ys.append(y)
                else:
                    lost.append(x)
        ax.plot(xs, ys, ".", alpha=0.6)
        if lost:  # faulted or never converged: an 'x' at the top edge
            edge = blended_transform_factory(ax.transData, ax.transAxes)
            ax.plot(lost, [0.98] * len(lost), "x", color="tab:red", transform=edge,
                    clip_on=False, label=f"faulted or never converged ({len(lost)})")  # fmt: skip
            ax.legend(fontsize=7, loc="upper left")
        if metric == RANGE_ERROR:
            ax.axhline(BAND_M, color="g", ls="--", lw=1)
        name = axis.path if index is None else f"{axis.path}[{index}]"
        ax.set_xlabel(name)
        ax.set_ylabel(metric)
        ax.set_title(f"{metric} per run against {name}")

    return panel

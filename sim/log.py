"""A preallocated, named signal log of `Outputs`, written as CSV.

Each column is one scalar signal with its unit; `SIGNALS` is the single table of them.
Rows are filled in place (no per-step growth), one per `log_every` steps.
"""

from __future__ import annotations

import io
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import IO, NamedTuple

import numpy as np

from sim.loop import Outputs
from sim.params import HeadingMode, PositionMode, SimParams
from sim.tracking import r_sigma

_XYZ = ("x", "y", "z")
POSITION_MODES = tuple(PositionMode)
HEADING_MODES = tuple(HeadingMode)


class _Part(NamedTuple):
    """The getter of part [start:stop] of a vector-valued field or property of Outputs."""

    name: str
    start: int
    stop: int

    def __call__(self, o: Outputs):
        return getattr(o, self.name)[self.start : self.stop]


# (column names, unit, getter) in column order
SIGNALS: tuple[tuple[tuple[str, ...], str, object], ...] = (
    (("t",), "s", lambda o: o.t),
    (("x", "y", "z"), "m", _Part("eta", 0, 3)),
    (("phi", "theta", "psi"), "rad", _Part("eta", 3, 6)),
    (("u", "v", "w"), "m/s", _Part("nu", 0, 3)),
    (("p", "q", "r"), "rad/s", _Part("nu", 3, 6)),
    (tuple(f"diver_{a}" for a in _XYZ), "m", lambda o: o.diver_p),
    (tuple(f"diver_v{a}" for a in _XYZ), "m/s", lambda o: o.diver_v),
    (tuple(f"diver_hat_{a}" for a in _XYZ), "m", lambda o: o.diver_p_hat),
    (tuple(f"diver_hat_v{a}" for a in _XYZ), "m/s", lambda o: o.diver_v_hat),
    (tuple(f"diver_var_{a}" for a in _XYZ), "m^2", _Part("diver_var", 0, 3)),
    (tuple(f"diver_var_v{a}" for a in _XYZ), "m^2/s^2", _Part("diver_var", 3, 6)),
    (tuple(f"p_d_{a}" for a in _XYZ), "m", lambda o: o.p_d),
    (tuple(f"p_d_site_{a}" for a in _XYZ), "m", lambda o: o.p_d_site),
    (("gamma", "gamma_d", "gamma_tilde"), "rad", lambda o: (o.gamma, o.gamma_d, o.gamma_tilde)),
    (("e_p_x", "e_p_y", "e_p_z"), "m", lambda o: o.e_p),
    (("v_p",), "m^2", lambda o: o.v_p),
    (("attitude_error", "psi_ref"), "rad", lambda o: (o.attitude_error, o.psi_ref)),
    (("psi_t",), "rad", lambda o: o.target_heading),
    (("v_theta",), "1", lambda o: o.v_theta),
    (("u_d", "v_d", "w_d"), "m/s", _Part("nu_d", 0, 3)),
    (("p_ref", "q_ref", "r_ref"), "rad/s", _Part("nu_d", 3, 6)),
    (("tau_X", "tau_Y", "tau_Z"), "N", _Part("tau", 0, 3)),
    (("tau_K", "tau_M", "tau_N"), "N m", _Part("tau", 3, 6)),
    (tuple(f"thrust_{i}" for i in range(1, 9)), "N", lambda o: o.thrust),
    (("saturation",), "1", lambda o: o.saturation),
    (("saturated_steps",), "count", lambda o: o.saturated_steps),
    (tuple(f"current_{a}" for a in _XYZ), "m/s", lambda o: o.current),
    (tuple(f"current_hat_{a}" for a in _XYZ), "m/s", lambda o: o.current_hat),
    (("range",), "m", lambda o: o.range),
    (("fix_age",), "s", lambda o: o.fix_age),
    (("reacquisitions",), "count", lambda o: o.tracker.n_reacquired),
    (("manoeuvre_probability",), "1", lambda o: o.tracker.manoeuvre_probability),  # IMM
    (("r_sigma",), "m", lambda o: r_sigma(o.params.tracking, o.tracker)),  # adaptive: R's estimate
    (("position_mode",), "index", lambda o: POSITION_MODES.index(o.position_mode)),
    (("heading_mode",), "index", lambda o: HEADING_MODES.index(o.heading_mode)),
)

COLUMNS: tuple[str, ...] = tuple(name for names, _, _ in SIGNALS for name in names)
UNITS: tuple[str, ...] = tuple(unit for names, unit, _ in SIGNALS for _ in names)
INDEX: dict[str, int] = {name: i for i, name in enumerate(COLUMNS)}


MAX_LOG_ROWS = 400_000  # 253 MiB of float64: 10 h at dt 0.01 s logging every 10th step fits


def log_rows(params: SimParams) -> int:
    """Rows `sim.runner.run` preallocates for `params` (at most one per `log_every` steps)."""
    return round(params.duration / params.dt) // params.log_every + 1


def log_bytes(rows: int) -> int:
    """Memory of a log of `rows` rows, bytes."""
    return rows * len(COLUMNS) * np.dtype(float).itemsize


def _slots() -> tuple[tuple[slice | int, object], ...]:
    """(columns, getter) for fill_row: one per SIGNALS entry, except that the entries that
    are consecutive parts of one vector (eta: x..z, phi..psi) read it once, in one slot
    (a property of Outputs computes on every read: two reads of eta cost 6 us)."""
    slots: list[tuple[slice | int, object]] = []
    for names, _, get in SIGNALS:
        first, last = INDEX[names[0]], INDEX[names[-1]]
        prev = slots[-1] if slots else None
        if (
            isinstance(get, _Part)
            and prev
            and isinstance(prev[1], _Part)
            and (prev[1].name == get.name and prev[1].stop == get.start and prev[0].stop == first)
        ):
            slots[-1] = (slice(prev[0].start, last + 1), prev[1]._replace(stop=get.stop))
        else:
            slots.append((first if len(names) == 1 else slice(first, last + 1), get))
    return tuple(slots)


_SLOTS = _slots()


def fill_row(o: Outputs, row: np.ndarray) -> None:
    """Write the signals of `o` into `row` (len(COLUMNS),) in place."""
    for where, get in _SLOTS:
        row[where] = get(o)


@dataclass
class Log:
    """Rows of signals; `rows()` holds what has been recorded.

    The array doubles when full, up to `max_rows`; past that the oldest half is dropped
    (amortised O(1) per row, so a console session can log for hours).
    """

    data: np.ndarray
    max_rows: int = 1_000_000
    n: int = 0

    @staticmethod
    def with_capacity(rows: int, max_rows: int = 1_000_000) -> Log:
        return Log(np.full((max(rows, 1), len(COLUMNS)), np.nan), max(rows, max_rows))

    def record(self, o: Outputs) -> None:
        if self.n == len(self.data):
            self._make_room()
        fill_row(o, self.data[self.n])
        self.n += 1

    def _make_room(self) -> None:
        if len(self.data) < self.max_rows:
            grown = np.full((min(2 * len(self.data), self.max_rows), len(COLUMNS)), np.nan)
            grown[: self.n] = self.data
            self.data = grown
        else:
            keep = self.n // 2
            self.data[:keep] = self.data[self.n - keep : self.n]
            self.n = keep

    def rows(self) -> np.ndarray:
        return self.data[: self.n]

    def column(self, name: str) -> np.ndarray:
        return self.data[: self.n, INDEX[name]]

    def columns(self, *names: str) -> np.ndarray:
        return self.data[: self.n, [INDEX[n] for n in names]]

    def csv_text(self) -> str:
        buffer = io.StringIO()
        self.write_csv_to(buffer)
        return buffer.getvalue()

    def write_csv_to(self, file: IO[str]) -> None:
        """The CSV, row by row (no copy of the whole text in memory)."""
        header = ",".join(f"{c} [{u}]" for c, u in zip(COLUMNS, UNITS, strict=True))
        np.savetxt(file, self.rows(), delimiter=",", fmt="%.9g", header=header, comments="")


@contextmanager
def staged(*paths: Path) -> Iterator[tuple[Path, ...]]:
    """Temporary paths beside `paths` to write to; renamed onto `paths` together when the
    block ends, deleted instead if it raises (Ctrl-C included): never a half-written file."""
    parts = tuple(path.with_name(path.name + ".part") for path in paths)
    try:
        yield parts
        for part, path in zip(parts, paths, strict=True):
            part.replace(path)
    finally:
        for part in parts:
            part.unlink(missing_ok=True)


def write_atomic(path: Path, content: bytes) -> None:
    """Write to a temporary file beside `path`, then rename: never a half-written file."""
    with staged(path) as (part,):
        part.write_bytes(content)

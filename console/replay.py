"""A logged moment shown again: one log row read as the outputs the scene draws.

`LoggedMoment` offers the fields of `sim.loop.Outputs` that `console.scene.SceneView` and
`console.status` read, from one row of a `sim.log.Log`, so a recording (a finished run or
a session's history) is drawn by the same scene code as the live loop. `log_until` is the
log up to a moment (a view, no copy) for the trails; `fixes_until` the USBL fixes up to it.
"""

from __future__ import annotations

import bisect
from collections.abc import Sequence

import numpy as np

from sim.frames import rot_to_quat, rot_zyx
from sim.log import HEADING_MODES, INDEX, POSITION_MODES, Log
from sim.loop import Outputs
from sim.params import SimParams


def _columns(*names: str) -> list[int]:
    return [INDEX[name] for name in names]


def _xyz(prefix: str) -> list[int]:
    return _columns(*(prefix + axis for axis in "xyz"))


_ETA = _columns("x", "y", "z", "phi", "theta", "psi")
_DIVER_P, _DIVER_V = _xyz("diver_"), _xyz("diver_v")
_DIVER_HAT, _DIVER_VAR = (
    _xyz("diver_hat_"),
    _columns(*(f"diver_var_{a}" for a in "xyz"), *(f"diver_var_v{a}" for a in "xyz")),
)
_P_D, _P_D_SITE = _xyz("p_d_"), _xyz("p_d_site_")
_CURRENT, _CURRENT_HAT = _xyz("current_"), _xyz("current_hat_")


class LoggedMoment:
    """The scene's view of log row `row` of a run with `params`."""

    poor_geometry = Outputs.poor_geometry  # from params and diver_var, as live

    def __init__(self, row: np.ndarray, params: SimParams) -> None:
        self.row = row
        self.params = params
        self.t = float(row[INDEX["t"]])
        self.eta = row[_ETA]
        self.auv_p = self.eta[:3]
        self.q_nb = rot_to_quat(rot_zyx(*self.eta[3:]))
        self.diver_p, self.diver_v = row[_DIVER_P], row[_DIVER_V]
        self.diver_p_hat, self.diver_var = row[_DIVER_HAT], row[_DIVER_VAR]
        self.p_d, self.p_d_site = row[_P_D], row[_P_D_SITE]
        self.current, self.current_hat = row[_CURRENT], row[_CURRENT_HAT]
        self.position_mode = POSITION_MODES[int(row[INDEX["position_mode"]])]
        self.heading_mode = HEADING_MODES[int(row[INDEX["heading_mode"]])]
        self.range, self.fix_age = float(row[INDEX["range"]]), float(row[INDEX["fix_age"]])
        self.saturation = float(row[INDEX["saturation"]])
        self.last_event = None  # sensor events are not logged
        self.target_heading = float(row[INDEX["psi_t"]])


def log_until(log: Log, i: int) -> Log:
    """Rows 0..i of `log`, sharing its memory."""
    return Log(log.data[: i + 1], log.max_rows, i + 1)


def fixes_until(
    fixes: Sequence[tuple[float, np.ndarray]], times: Sequence[float], t: float
) -> Sequence[tuple[float, np.ndarray]]:
    """The fixes delivered at or before t; `times` are their times, ascending."""
    return fixes[: bisect.bisect_right(times, t + 1e-9)]

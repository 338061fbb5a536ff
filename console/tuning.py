"""The values an operator can tune, with units and the bounds the server enforces.

viser trusts its clients, so every value from a browser goes through `Bounded.clamp`
before it becomes a command: not a finite number -> rejected, outside [lo, hi] -> clamped.
A `ParamSlider` edits one `SimParams` field over that field's own range
(`sim.config.field_range`), narrowed where the range is far wider than useful. Vector
values (current, diver swimming, dragged positions) are entered as bounded components.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sim.config import field_range
from sim.params import UsblModel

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
    *MODEL_SLIDERS,
)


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

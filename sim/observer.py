"""Ocean-current observer (paper Section V-D, after its reference [35]).

The vehicle measures its velocity over ground v_g = v_r + R^T V_c (DVL bottom lock) and
knows a nominal model. The observer predicts v_r with the model and corrects both
estimates with the innovation y~ = v_g - v_r_hat - R^T V_c_hat (shared/design/MODEL.md):

    d v_r_hat / dt = f_model(v_r_hat, omega, tau) + l1 y~
    d V_c_hat / dt = l2 R y~

Why this one: the DVL gives ground velocity only, and the model-based form needs nothing
else; the kinematic alternative needs the water-relative velocity. The current is
observable when the vehicle moves through the water (damping couples v_r to the model) or
turns; with the exact model the error converges, with model error it stays bounded.
Integrated by forward Euler at the control step.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from sim.control import kernels
from sim.params import Gains, VehicleParams


class ObserverState(NamedTuple):
    v_r_hat: np.ndarray  # (3,) body velocity relative to water, m/s
    current_hat_n: np.ndarray  # (3,) V_c estimate in {N}, m/s


def step_observer(
    nominal: VehicleParams,
    gains: Gains,
    s: ObserverState,
    v_ground_b: np.ndarray,
    omega_b: np.ndarray,
    R_nb: np.ndarray,
    tau: np.ndarray,
    dt: float,
) -> ObserverState:
    """One forward-Euler step of the observer; f_model is the nominal model's (10)
    (`sim.control_kernel.observer_step`)."""
    m, m_inv, d_lin, d_quad, net, arm = nominal.plant.columns
    out = np.empty(6)
    kernels().observer_step(gains.vector, m, m_inv, d_lin, d_quad, net, arm, s.v_r_hat,
                            s.current_hat_n, v_ground_b, omega_b, R_nb, tau, dt, out)  # fmt: skip
    return ObserverState(v_r_hat=out[:3], current_hat_n=out[3:])

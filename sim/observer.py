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

from dataclasses import dataclass

import numpy as np

from sim.params import Gains, VehicleParams


@dataclass(frozen=True)
class ObserverState:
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
    m1, m2, m3 = nominal.m_diag[:3].tolist()
    u, v, w = s.v_r_hat.tolist()
    p, q, r = omega_b.tolist()
    dl, dq = nominal.d_lin, nominal.d_quad
    net = nominal.weight - nominal.buoyancy
    g1, g2, g3 = (net * R_nb[2]).tolist()  # -g(eta)[:3]
    t1, t2, t3 = tau[:3].tolist()
    f_model = np.array(  # linear rows of (10): (tau - w x (M_v v) - D(v) v - g) / M_v
        [
            (t1 - (q * m3 * w - r * m2 * v) - (dl[0] + dq[0] * abs(u)) * u + g1) / m1,
            (t2 - (r * m1 * u - p * m3 * w) - (dl[1] + dq[1] * abs(v)) * v + g2) / m2,
            (t3 - (p * m2 * v - q * m1 * u) - (dl[2] + dq[2] * abs(w)) * w + g3) / m3,
        ]
    )
    innovation = v_ground_b - s.v_r_hat - R_nb.T @ s.current_hat_n
    v_r_hat = s.v_r_hat + dt * (f_model + gains.observer_l1 * innovation)
    current_hat_n = s.current_hat_n + dt * gains.observer_l2 * (R_nb @ innovation)
    return ObserverState(v_r_hat, current_hat_n)

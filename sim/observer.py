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

from sim.params import Gains, VehicleParams
from sim.vehicle import model_forces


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
    """One forward-Euler step of the observer; f_model is the nominal model's (10)."""
    u, v, w = s.v_r_hat.tolist()
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R_nb.tolist()
    nu = [u, v, w, *omega_b.tolist()]
    forces = model_forces(nominal.plant, nu, [r20, r21, r22], nu)
    i1, i2, i3 = nominal.plant.m_inv[:3]
    t1, t2, t3 = tau[:3].tolist()
    f1, f2, f3 = i1 * (t1 - forces[0]), i2 * (t2 - forces[1]), i3 * (t3 - forces[2])  # (10)
    c1, c2, c3 = s.current_hat_n.tolist()
    g1, g2, g3 = v_ground_b.tolist()
    y1 = g1 - u - (r00 * c1 + r10 * c2 + r20 * c3)  # innovation y~ = v_g - v_r_hat - R^T V_c_hat
    y2 = g2 - v - (r01 * c1 + r11 * c2 + r21 * c3)
    y3 = g3 - w - (r02 * c1 + r12 * c2 + r22 * c3)
    l1, l2 = gains.observer_l1 * dt, gains.observer_l2 * dt
    v_r_hat = np.array((u + dt * f1 + l1 * y1, v + dt * f2 + l1 * y2, w + dt * f3 + l1 * y3))
    current_hat_n = np.array(
        (
            c1 + l2 * (r00 * y1 + r01 * y2 + r02 * y3),  # V_c_hat += l2 R y~ dt
            c2 + l2 * (r10 * y1 + r11 * y2 + r12 * y3),
            c3 + l2 * (r20 * y1 + r21 * y2 + r22 * y3),
        )
    )
    return ObserverState(v_r_hat=v_r_hat, current_hat_n=current_hat_n)

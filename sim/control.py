"""Inner-outer loop controller, paper Section V-B/C and Theorem 1.

Outer loop: moving path following, eq. (16)-(17) / (35)-(36); attitude set-point
regulation on SO(3), eq. (25) / (34); inner loop inverting the dynamics, eq. (29) / (33).

The saturation sigma of eq. (16)-(17) is sigma(x) = x / sqrt(1 + |x|^2) (smooth, odd,
x^T sigma(x) > 0, |sigma| < 1), so the feedback velocity of (16) never exceeds lambda_p.

The control law itself is compiled (`sim.control_kernel`, the code the loop runs); the
functions here call it with the params' own types, for the tests and the tools.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import numpy as np

from sim.params import Gains, VehicleParams


def saturate(x: np.ndarray | float) -> np.ndarray | float:
    """sigma(x) = x / sqrt(1 + |x|^2)."""
    if isinstance(x, float):
        return x / math.sqrt(1.0 + x * x)
    return x / math.sqrt(1.0 + float(x @ x))


def saturate_integral(k: float, s: float) -> float:
    """int_0^s sigma(k u) du = (sqrt(1 + k^2 s^2) - 1) / k, for V_p of eq. (18)."""
    return (math.sqrt(1.0 + k * k * s * s) - 1.0) / k


class PathReference(NamedTuple):
    """What the outer loop needs from guidance, in {N}."""

    p_d_n: np.ndarray  # p_d, eq. (11) (plus any transition offset)
    v_ff_n: np.ndarray  # v_t + R_t (dp_d^t/dgamma gamma_dot_d + S(w_t) p_d^t), eq. (16)
    dpd_dgamma_n: np.ndarray  # R_t dp_d^t/dgamma; zero when not following a path
    gamma_dot_d: float  # rad/s
    gamma_tilde: float  # gamma - gamma_d, eq. (15a), wrapped to [-pi, pi)
    w_t: float = 0.0  # rad/s, the target frame's turn rate about the vertical, (12)


def outer_loop(
    gains: Gains,
    ref: PathReference,
    p_n: np.ndarray,
    R_nb: np.ndarray,
    current_hat_n: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, float]:
    """(v_d, e_p, gamma_dot) of eq. (35) and (36), with V_c replaced by its estimate
    (`sim.control_kernel.outer_loop`, the loop's code)."""
    v_d, e_p, gamma_dot = kernels().outer_loop(
        gains.vector, R_nb, p_n, ref.p_d_n, current_hat_n, ref.v_ff_n, ref.dpd_dgamma_n,
        ref.gamma_dot_d, ref.gamma_tilde,
    )  # fmt: skip
    return np.array(v_d), np.array(e_p), gamma_dot


def path_lyapunov(gains: Gains, e_p: np.ndarray, gamma_tilde: float) -> float:
    """V_p = e_p^T e_p / 2 + rho int_0^gamma~ sigma(k s) ds.

    Deviation: eq. (18) prints rho/k in front of the integral, but its derivative (19) needs
    rho alone for the cross terms to cancel with (17); this is the function (19)-(20) use.
    """
    return 0.5 * float(e_p @ e_p) + gains.rho_gamma * saturate_integral(
        gains.k_gamma_tilde, gamma_tilde
    )


def attitude_error(gains: Gains, R_nb: np.ndarray, R_d: np.ndarray) -> tuple[np.ndarray, float]:
    """(R_e, V_Theta): R_e = R_v^T R_d, eq. (21); V_Theta = tr((I - R_e) Q Q^T), eq. (23)/(26)
    (`sim.control_kernel.attitude_error`)."""
    R_e = np.empty((3, 3))
    return R_e, kernels().attitude_error(gains.vector, R_nb, R_d, R_e)


def attitude_loop(gains: Gains, R_e: np.ndarray) -> np.ndarray:
    """omega_d = K_omega S^{-1}(R_e Q Q^T - Q Q^T R_e^T), eq. (25) / (34)
    (`sim.control_kernel.attitude_loop`)."""
    return np.array(kernels().attitude_loop(gains.vector, R_e))


def inner_loop(
    nominal: VehicleParams,
    gains: Gains,
    nu_d: np.ndarray,
    nu_r_hat: np.ndarray,
    R_nb: np.ndarray,
    nu_d_dot: np.ndarray,
) -> np.ndarray:
    """tau = -K_d e_d [+ M nu_d_dot] + D(nu_r) nu_d + C(nu_r) nu_r + g(eta), eq. (29) / (33),
    with the nominal model (`sim.control_kernel.inner_loop`)."""
    m, _, d_lin, d_quad, net, arm = nominal.plant.columns
    tau = np.empty(6)
    kernels().inner_loop(gains.vector, m, d_lin, d_quad, net, arm, nu_d, nu_r_hat, R_nb,
                         nu_d_dot, tau)  # fmt: skip
    return tau


@functools.cache
def kernels():
    """sim.control_kernel, imported by the first use: numba is spared to a process that
    never steps, such as the console's front (sim.guidance imports this module)."""
    from sim import control_kernel

    return control_kernel

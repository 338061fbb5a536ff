"""Inner-outer loop controller, paper Section V-B/C and Theorem 1.

Outer loop: moving path following, eq. (16)-(17) / (35)-(36); attitude set-point
regulation on SO(3), eq. (25) / (34); inner loop inverting the dynamics, eq. (29) / (33).

The saturation sigma of eq. (16)-(17) is sigma(x) = x / sqrt(1 + |x|^2) (smooth, odd,
x^T sigma(x) > 0, |sigma| < 1), so the feedback velocity of (16) never exceeds lambda_p.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from sim.params import Gains, VehicleParams
from sim.vehicle import model_forces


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
    """(v_d, e_p, gamma_dot) of eq. (35) and (36), with V_c replaced by its estimate.

    Evaluated in {N} and rotated once: sigma(x) depends on x through |x| only, so
    sigma(R^T x) = R^T sigma(x), and e_p^T R_v^T R_t dp/dgamma = (p - p_d)^T dp_d/dgamma.
    Written out in floats, as `model_forces` (three times faster than numpy on 3-vectors).
    """
    R = R_nb.tolist()
    d = [a - b for a, b in zip(p_n.tolist(), ref.p_d_n.tolist(), strict=True)]
    e_p = _transposed_times(R, d)  # (13)
    lam, k = gains.lambda_p, gains.k_p
    root = math.sqrt(1.0 + (k / lam) ** 2 * _dot(d, d))
    feedback = [-k * di / root for di in d]  # -lam sigma(k/lam e), (16)
    w = [
        f - c + v
        for f, c, v in zip(feedback, current_hat_n.tolist(), ref.v_ff_n.tolist(), strict=True)
    ]
    v_d = _limit(gains, _transposed_times(R, w))  # (35)
    coupling = _dot(d, ref.dpd_dgamma_n.tolist())
    gamma_dot = ref.gamma_dot_d - gains.k_gamma * (
        gains.rho_gamma * saturate(gains.k_gamma_tilde * ref.gamma_tilde) - coupling
    )  # (36)
    return np.array(v_d), np.array(e_p), gamma_dot


def _transposed_times(R: list[list[float]], a: list[float]) -> list[float]:
    """R^T a, R given by its rows."""
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R
    x, y, z = a
    return [r00 * x + r10 * y + r20 * z, r01 * x + r11 * y + r21 * z, r02 * x + r12 * y + r22 * z]


def _dot(a: list[float], b: list[float]) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _limit(gains: Gains, v_d: list[float]) -> list[float]:
    """Scale v_d down, keeping its direction, to the vehicle's surge/sway/heave limits.
    Beyond the paper: (35) alone is unbounded when its feed-forward is (a fast diver or
    current); the proof of Proposition 1 assumes no limit."""
    u, v, w = v_d
    lu, lv, lw = gains.speed_limits
    excess = max(abs(u) / lu, abs(v) / lv, abs(w) / lw)
    return [u / excess, v / excess, w / excess] if excess > 1.0 else v_d


def path_lyapunov(gains: Gains, e_p: np.ndarray, gamma_tilde: float) -> float:
    """V_p = e_p^T e_p / 2 + rho int_0^gamma~ sigma(k s) ds.

    Deviation: eq. (18) prints rho/k in front of the integral, but its derivative (19) needs
    rho alone for the cross terms to cancel with (17); this is the function (19)-(20) use.
    """
    return 0.5 * float(e_p @ e_p) + gains.rho_gamma * saturate_integral(
        gains.k_gamma_tilde, gamma_tilde
    )


def attitude_error(gains: Gains, R_nb: np.ndarray, R_d: np.ndarray) -> tuple[np.ndarray, float]:
    """(R_e, V_Theta): R_e = R_v^T R_d, eq. (21); V_Theta = tr((I - R_e) Q Q^T), eq. (23)/(26)."""
    R_e = R_nb.T @ R_d
    q0, q1, q2 = gains.qqt  # Q Q^T is diagonal
    return R_e, q0 * (1.0 - R_e[0, 0]) + q1 * (1.0 - R_e[1, 1]) + q2 * (1.0 - R_e[2, 2])


def attitude_loop(gains: Gains, R_e: np.ndarray) -> np.ndarray:
    """omega_d = K_omega S^{-1}(R_e Q Q^T - Q Q^T R_e^T), eq. (25) / (34).

    With Q Q^T = diag(q), A = R_e Q Q^T has A_ij = R_e,ij q_j and S^{-1}(A - A^T) =
    (A_21 - A_12, A_02 - A_20, A_10 - A_01).
    """
    (_, r01, r02), (r10, _, r12), (r20, r21, _) = R_e.tolist()
    q0, q1, q2 = gains.qqt
    k = gains.k_omega
    return np.array(
        (k * (r21 * q1 - r12 * q2), k * (r02 * q2 - r20 * q0), k * (r10 * q0 - r01 * q1))
    )


def inner_loop(
    nominal: VehicleParams,
    gains: Gains,
    nu_d: np.ndarray,
    nu_r_hat: np.ndarray,
    R_nb: np.ndarray,
    nu_d_dot: np.ndarray,
) -> np.ndarray:
    """tau = -K_d e_d [+ M nu_d_dot] + D(nu_r) nu_d + C(nu_r) nu_r + g(eta), eq. (29) / (33).

    The restoring term g(eta) of the nominal model is added (the paper's (10) has none; the
    plant does). K_d = kd_bandwidth diag(M): each axis of e_d decays at least at
    kd_bandwidth + D/M, eq. (31)-(32).
    """
    nu = nu_r_hat.tolist()
    forces = model_forces(nominal.plant, nu, R_nb[2].tolist(), nu_d.tolist())
    tau = forces - gains.kd_bandwidth * nominal.m_diag * (nu_r_hat - nu_d)
    if gains.use_accel_feedforward:
        tau = tau + nominal.m_diag * nu_d_dot
    return tau

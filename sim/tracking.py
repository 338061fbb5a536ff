"""Diver tracking Kalman filter, paper Section IV, eq. (1)-(8), with filterpy.

State x = [p_t; v_t] (6,): diver position (m) and velocity (m/s) in {N}, constant-velocity
model (3), position-only fixes (4). The filter runs at the USBL fix times; between fixes the
guidance reads the estimate propagated to the current time, `estimate_at`.

Beyond the paper: the prediction uses the actual time since the last fix (equal to Ts in
the paper's scenario), a missed fix is a prediction only (coasting), and a fix whose
squared Mahalanobis distance exceeds a chi-square gate is rejected as an outlier.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import predict, update

from sim.params import FilterParams

H = np.hstack((np.eye(3), np.zeros((3, 3))))  # (4) position-only measurement
H.setflags(write=False)


@dataclass(frozen=True, slots=True)
class TrackerState:
    x: np.ndarray  # (6,) estimate at time t
    P: np.ndarray  # (6, 6) covariance at time t
    t: float  # time of the estimate, s
    t_last_fix: float  # time of the last accepted fix, s
    n_accepted: int = 0
    n_rejected: int = 0
    n_missed: int = 0
    last_nis: float = 0.0  # squared Mahalanobis distance of the last fix


def transition(dt: float) -> np.ndarray:
    """Phi of eq. (3)."""
    F = np.eye(6)
    F[0, 3] = F[1, 4] = F[2, 5] = dt
    return F


def process_noise(fp: FilterParams, dt: float) -> np.ndarray:
    """Q of eq. (7): random (piecewise constant) acceleration of std sigma_q over dt."""
    return Q_discrete_white_noise(dim=2, dt=dt, var=fp.sigma_q**2, block_size=3, order_by_dim=False)


def measurement_noise(fp: FilterParams) -> np.ndarray:
    """R of eq. (8), variances on the diagonal."""
    return np.diag(fp.r_diag)


def initial_tracker(fp: FilterParams, z0_n: np.ndarray, t: float) -> TrackerState:
    """Position at the first fix, velocity zero (paper Section VI)."""
    x = np.concatenate((z0_n, np.zeros(3)))
    P = np.diag([fp.p0_pos] * 3 + [fp.p0_vel] * 3)
    return TrackerState(x=x, P=P, t=t, t_last_fix=t)


def coast(fp: FilterParams, s: TrackerState, t: float) -> TrackerState:
    """Prediction to time t, eq. (5), with P <- Phi P Phi^T + Q."""
    dt = t - s.t
    x, P = predict(s.x, s.P, transition(dt), process_noise(fp, dt))
    return replace(s, x=x, P=P, t=t)


def process_fix(
    fp: FilterParams, s: TrackerState, t: float, z_n: np.ndarray | None
) -> TrackerState:
    """Predict to the fix time t, then update with z_n by eq. (6) unless it is missing or
    fails the gate."""
    s = coast(fp, s, t)
    if z_n is None:
        return replace(s, n_missed=s.n_missed + 1)
    R = measurement_noise(fp)
    y = z_n - H @ s.x  # innovation
    S = H @ s.P @ H.T + R
    nis = float(y @ np.linalg.solve(S, y))
    if nis > fp.gate_chi2:
        return replace(s, n_rejected=s.n_rejected + 1, last_nis=nis)
    x, P = update(s.x, s.P, z_n, R, H)  # (6), Joseph form
    return replace(s, x=x, P=P, t_last_fix=t, n_accepted=s.n_accepted + 1, last_nis=nis)


def estimate_at(s: TrackerState, t: float) -> tuple[np.ndarray, np.ndarray]:
    """(p_t_hat, v_t_hat) propagated from the last fix to time t with the CV model."""
    return s.x[:3] + s.x[3:] * (t - s.t), s.x[3:]


def covariance_diag_at(fp: FilterParams, s: TrackerState, t: float) -> np.ndarray:
    """diag of Phi P Phi^T + Q at time t (6,), without forming the matrices."""
    dt = t - s.t
    d, c = np.diagonal(s.P), np.diagonal(s.P, 3)  # variances; position-velocity covariances
    q = fp.sigma_q**2
    var_p = d[:3] + 2.0 * dt * c + dt * dt * d[3:] + q * dt**4 / 4.0
    return np.concatenate((var_p, d[3:] + q * dt * dt))

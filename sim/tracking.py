"""Diver tracking Kalman filter, paper Section IV, eq. (1)-(8), with filterpy's equations.

State x = [p_t; v_t] (6,): diver position (m) and velocity (m/s) in {N}, constant-velocity
model (3). The filter's sampling time T_s (`FilterParams.sample_s`, by default the control
step) is not the fixes' observation time (1 s in the paper): the state and covariance are
predicted every T_s with (3) and (7), and updated when a fix arrives. The n predictions
between two fixes are applied at once when the next fix comes, in closed form
(`accumulated_noise`: the same mean and covariance as n predictions, to rounding), and
`estimate_at` / `covariance_diag_at` give the prediction at any time in between. The older
reading (one prediction over the whole time since the last fix, T_s = the fix interval) is
`FilterParams.predict_per_fix`.

Measurements: a tracker update takes a `Measurement`, z = h(x) + v with v ~ N(0, R). A kind
of measurement is a subclass that says what h(x) and its Jacobian H are (`predict`) and how
a residual is formed (`residual`, e.g. wrapping an angle); `update` does the rest for every
kind: prediction to the measurement time, a chi-square gate on the innovation, and the
(extended) Kalman update (6) in Joseph form. `PositionFix` is the USBL fix of (4).

Beyond the paper: a missed fix is a prediction only (coasting), and a measurement whose
squared Mahalanobis distance exceeds a chi-square gate is rejected as an outlier.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from functools import lru_cache

import numpy as np
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import IMMEstimator, KalmanFilter
from scipy.stats import chi2

from sim.params import FilterParams, SensorParams, TrackerKind, UsblModel

H = np.hstack((np.eye(3), np.zeros((3, 3))))  # (4) position-only measurement
H.setflags(write=False)
SAMPLE_TOLERANCE = 1e-9  # a fix time within this many T_s of a sample counts as on it
_I6 = np.eye(6)
_I6.setflags(write=False)
_I3, _J3 = np.arange(3), np.arange(3, 6)
MU0 = (0.9, 0.1)  # IMM prior: near-constant velocity, manoeuvre
MIN_VARIANCE = 1e-4  # m^2: a noiseless sensor still gets a proper R
ADAPTIVE_MIN_FIXES = 5  # fixes before the adaptive R moves off r_diag
ANY_GATED_FACTOR = 3  # gated fixes in a row, x reacquire_fixes, that re-initialise anyway


@dataclass(frozen=True, slots=True)
class TrackerState:
    x: np.ndarray  # (6,) estimate at time t
    P: np.ndarray  # (6, 6) covariance at time t
    t: float  # time of the estimate (the last measurement processed), s
    t_last_fix: float  # time of the last accepted measurement, s
    n_accepted: int = 0
    n_rejected: int = 0
    n_missed: int = 0
    last_nis: float = 0.0  # squared Mahalanobis distance of the last measurement
    gated: tuple[tuple[float, np.ndarray], ...] = ()  # the last (<= 2) gated fixes (t, z)
    gated_run: int = 0  # consecutive gated fixes consistent with a constant velocity
    gated_streak: int = 0  # consecutive gated fixes
    n_reacquired: int = 0  # re-initialisations on such a run
    t_reacquired: float = -math.inf  # s, time of the last one
    models: tuple[tuple[np.ndarray, np.ndarray], ...] = ()  # IMM: each model's (x, P) at t
    mu: np.ndarray | None = None  # IMM: model probabilities (near-CV, manoeuvre)
    window: tuple[np.ndarray, ...] = ()  # adaptive: y^2 - diag(H P H^T) of the last fixes
    r_hat: np.ndarray | None = None  # adaptive: the R diagonal in use, m^2

    @property
    def manoeuvre_probability(self) -> float:
        """IMM: the probability of the manoeuvre model (0 for the trackers without one)."""
        return float(self.mu[1]) if self.mu is not None else 0.0


def r_sigma(fp: FilterParams, s: TrackerState) -> float:
    """sqrt of the mean diagonal of the filter's R, m: the adaptive tracker's estimate, else
    r_diag (with match_sensor the fixes carry the sensor's R instead)."""
    r = s.r_hat.tolist() if s.r_hat is not None else fp.r_diag
    return math.sqrt(sum(r) / len(r))  # as np.mean, a fifth of its time


@dataclass(frozen=True, slots=True)
class Measurement:
    """One reading of the diver state, z = h(x) + v, v ~ N(0, R), taken at time t.

    A new kind (a range, a bearing) subclasses this with its own fields (e.g. the sensor's
    position) and overrides `predict` (and `residual` if z has angles); `update` then
    gates and applies it like a USBL fix."""

    z: np.ndarray  # (m,) the reading
    R: np.ndarray  # (m, m) its noise covariance

    def predict(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(h(x), H = dh/dx at x), shapes (m,) and (m, 6)."""
        raise NotImplementedError

    def residual(self, z_hat: np.ndarray) -> np.ndarray:
        """z - h(x); override to wrap angles."""
        return self.z - z_hat


@dataclass(frozen=True, slots=True)
class PositionFix(Measurement):
    """A position fix of the diver in {N}, eq. (4): h(x) = p_t, H = [I 0]."""

    def predict(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return x[:3], H


def transition(dt: float) -> np.ndarray:
    """Phi of eq. (3) over dt."""
    F = np.eye(6)
    F[0, 3] = F[1, 4] = F[2, 5] = dt
    return F


def process_noise(fp: FilterParams, dt: float) -> np.ndarray:
    """Q of eq. (7): random (piecewise constant) acceleration of std sigma_q over dt."""
    return Q_discrete_white_noise(dim=2, dt=dt, var=fp.sigma_q**2, block_size=3, order_by_dim=False)


def measurement_noise(fp: FilterParams) -> np.ndarray:
    """R of eq. (8), variances on the diagonal."""
    return np.diag(fp.r_diag)


def sensor_noise(sp: SensorParams, z_n: np.ndarray, p_auv_n: np.ndarray) -> np.ndarray:
    """R that matches the USBL model (`match_sensor`): sigma_xyz^2 I for the paper's fixes;
    for the realistic model, the range variance along the line of sight and the angular
    one (r sigma_angle, inflated towards the horizontal) across it, at the fix's range."""
    if sp.usbl_model is UsblModel.PAPER:
        return np.eye(3) * max(sp.sigma_xyz**2, MIN_VARIANCE)
    d = z_n - p_auv_n
    r = max(float(np.linalg.norm(d)), 1e-6)
    u = d / r
    sigma_angle = math.radians(sp.sigma_angle_deg)
    sigma_angle *= 1.0 + (sp.horizontal_inflation - 1.0) * (1.0 - u[2] * u[2])  # cos^2(el)
    along = (sp.sigma_range_m + sp.sigma_range_frac * r) ** 2
    across = (r * sigma_angle) ** 2
    uu = np.outer(u, u)
    return along * uu + across * (np.eye(3) - uu) + MIN_VARIANCE * np.eye(3)


def sample_steps(ts: float, dt: float) -> tuple[int, float]:
    """(n, r): dt spans n whole filter samples of T_s = ts and a remainder r in [0, ts)."""
    if dt <= 0.0 or math.isinf(ts):
        return 0, max(dt, 0.0)
    n = math.floor(dt / ts + SAMPLE_TOLERANCE)
    return n, max(dt - n * ts, 0.0)


def accumulated_noise(q: float, ts: float, dt: float) -> tuple[float, float, float]:
    """Per axis (position, cross, velocity) of the process noise that predicting over dt in
    steps of T_s = ts adds: n predictions by (3) and (7) with T_s, then one over the
    remainder r. Closed form of sum_i Phi(i T) Q(T) Phi(i T)^T (i < n), with Q(T) of (7):
    q T^4 n (4 n^2 - 1) / 12, q T^3 n^2 / 2, q T^2 n."""
    n, r = sample_steps(ts, dt)
    return noise_of_steps(q, ts if n else 0.0, n, r)


def noise_of_steps(q, ts, n, r):
    """`accumulated_noise` of n steps of ts and a remainder r; floats or arrays alike (the
    batch engine's per-run values). ts must be finite: 0 where n = 0."""
    pp = q * ts**4 * n * (4.0 * n * n - 1.0) / 12.0
    pv = q * ts**3 * n * n / 2.0
    vv = q * ts**2 * n
    pp = pp + 2.0 * r * pv + r * r * vv + q * r**4 / 4.0  # Phi(r) (.) Phi(r)^T + Q(r), (7)
    pv = pv + r * vv + q * r**3 / 2.0
    return pp, pv, vv + q * r * r


def _noise_matrix(fp: FilterParams, dt: float) -> np.ndarray:
    pp, pv, vv = accumulated_noise(fp.sigma_q**2, fp.sample_period, dt)
    return np.kron(np.array([[pp, pv], [pv, vv]]), np.eye(3))


def initial_tracker(fp: FilterParams, z0_n: np.ndarray, t: float) -> TrackerState:
    """Position at the first fix, velocity zero (paper Section VI); every IMM model there
    with the prior MU0, an adaptive R at r_diag with an empty window."""
    x = np.concatenate((z0_n, np.zeros(3)))
    P = np.diag([fp.p0_pos] * 3 + [fp.p0_vel] * 3)
    return _for_kind(fp, TrackerState(x=x, P=P, t=t, t_last_fix=t))


def coast(fp: FilterParams, s: TrackerState, t: float) -> TrackerState:
    """Prediction to time t, eq. (5) with (3) and P <- Phi P Phi^T + Q every T_s."""
    F = transition(t - s.t)
    x = F @ s.x
    P = F @ s.P @ F.T + _noise_matrix(fp, t - s.t)
    return replace(s, x=x, P=P, t=t)


@lru_cache(maxsize=16)
def gate_threshold(gate_chi2: float, dim: int) -> float:
    """The gate for an m-dimensional innovation at the same tail probability as gate_chi2
    is for a 3-D fix (16.27: 99.9 %)."""
    return gate_chi2 if dim == 3 else float(chi2.ppf(chi2.cdf(gate_chi2, 3), dim))


def update(fp: FilterParams, s: TrackerState, t: float, m: Measurement | None) -> TrackerState:
    """Predict to the measurement time t, then update with m by eq. (6) (linearised at the
    prediction for a nonlinear h) unless it is missing or fails the gate. The tracker kind
    (`fp.kind`) decides how: the CV filter, the IMM, or the CV filter with adaptive R."""
    s = _for_kind(fp, s)
    if fp.kind == TrackerKind.IMM:
        return _imm_update(fp, s, t, m)
    s = coast(fp, s, t)
    if m is None:
        return replace(s, n_missed=s.n_missed + 1)
    if fp.kind == TrackerKind.ADAPTIVE and m.z.size == s.r_hat.size:
        learning = fp.match_sensor and len(s.window) < ADAPTIVE_MIN_FIXES  # start at the sensor's
        return _adaptive_update(fp, s, t, m if learning else replace(m, R=np.diag(s.r_hat)))
    return _kf_update(fp, s, t, m)


def _for_kind(fp: FilterParams, s: TrackerState) -> TrackerState:
    """s carried over to the kind fp asks for (the kind may change live): an IMM starts
    with both models at the estimate, an adaptive R at r_diag."""
    if fp.kind == TrackerKind.IMM and s.mu is None:
        return replace(s, models=((s.x, s.P), (s.x, s.P)), mu=np.array(MU0))
    if fp.kind == TrackerKind.ADAPTIVE and s.r_hat is None:
        return replace(s, r_hat=np.asarray(fp.r_diag, float))
    return s


def _innovation(fp: FilterParams, x, P, m: Measurement):
    """(y, H, S^-1, nis, passes the gate) of m at the prediction (x, P)."""
    z_hat, Hm = m.predict(x)
    y = m.residual(z_hat)  # innovation
    S_inv = np.linalg.inv(Hm @ P @ Hm.T + m.R)  # once, for the NIS and the gain
    nis = float(y @ S_inv @ y)
    return y, Hm, S_inv, nis, nis <= gate_threshold(fp.gate_chi2, y.size)


def _kf_update(fp: FilterParams, s: TrackerState, t: float, m: Measurement) -> TrackerState:
    """The gate and update (6) of the predicted s."""
    y, Hm, S_inv, nis, passes = _innovation(fp, s.x, s.P, m)
    if not passes:
        return replace(s, n_rejected=s.n_rejected + 1, last_nis=nis)
    K = s.P @ Hm.T @ S_inv  # (6)
    I_KH = _I6 - K @ Hm
    P = I_KH @ s.P @ I_KH.T + K @ m.R @ K.T  # Joseph form, as filterpy's update
    return replace(s, x=s.x + K @ y, P=P, t_last_fix=t, n_accepted=s.n_accepted + 1, last_nis=nis)


def _adaptive_update(fp: FilterParams, s: TrackerState, t: float, m: Measurement):
    """The CV update with R = diag(r_hat), then r_hat from the innovations of the last
    `adaptive_window` fixes: R = mean(y y^T) - H P- H^T (Mehra 1970; Mohamed and
    Schwarz 1999), its diagonal bounded to [adaptive_r_min, adaptive_r_max]."""
    prior = s
    s = _kf_update(fp, s, t, m)
    if s.n_accepted > prior.n_accepted:  # residual form: e e^T + H P+ H^T, positive
        z_hat, Hm = m.predict(s.x)
        e = m.residual(z_hat)
        sample = e * e + np.diagonal(Hm @ s.P @ Hm.T)
    else:  # a gated fix counts too, by its innovation: R may be what gates it
        z_hat, Hm = m.predict(prior.x)
        y = m.residual(z_hat)
        sample = np.maximum(y * y - np.diagonal(Hm @ prior.P @ Hm.T), 0.0)
    window = (*prior.window, sample)[-fp.adaptive_window :]
    r_hat = s.r_hat
    if len(window) >= ADAPTIVE_MIN_FIXES:
        r_hat = np.clip(np.mean(window, axis=0), fp.adaptive_r_min, fp.adaptive_r_max)
    return replace(s, window=window, r_hat=r_hat)


def _imm_update(fp: FilterParams, s: TrackerState, t: float, m: Measurement | None):
    """filterpy's IMMEstimator over the two models from s: mixing and prediction to t
    (each model every T_s, its own sigma_q), the gate on the combined prediction, then the
    update of each model and of the mode probabilities. A missed or gated fix leaves the
    prediction, with mu the predicted mode probabilities."""
    dt = t - s.t
    filters = []
    for (x, P), q in zip(s.models, (fp.sigma_q, fp.manoeuvre_sigma_q), strict=True):
        kf = KalmanFilter(dim_x=6, dim_z=3 if m is None else m.z.size)
        kf.x, kf.P, kf.F = x.copy(), P.copy(), transition(dt)
        kf.Q = _noise_matrix(replace(fp, sigma_q=q), dt)
        filters.append(kf)
    p = fp.switch_prob
    imm = IMMEstimator(filters, s.mu.copy(), np.array([[1.0 - p, p], [p, 1.0 - p]]))
    imm.predict()
    predicted = replace(s, t=t, x=imm.x.copy(), P=imm.P.copy(), mu=imm.cbar.copy(),
                        models=tuple((f.x.copy(), f.P.copy()) for f in filters))  # fmt: skip
    if m is None:
        return replace(predicted, n_missed=s.n_missed + 1)
    y, Hm, _, nis, passes = _innovation(fp, predicted.x, predicted.P, m)
    if not passes:
        return replace(predicted, n_rejected=s.n_rejected + 1, last_nis=nis)
    for f in filters:
        f.H, f.R = Hm, m.R
    imm.update(y + Hm @ predicted.x)  # linearised at the combined prediction
    return replace(
        predicted, x=imm.x.copy(), P=imm.P.copy(), mu=imm.mu.copy(),
        models=tuple((f.x.copy(), f.P.copy()) for f in filters),
        t_last_fix=t, n_accepted=s.n_accepted + 1, last_nis=nis,
    )  # fmt: skip


def process_fix(
    fp: FilterParams,
    s: TrackerState,
    t: float,
    z_n: np.ndarray | None,
    R: np.ndarray | None = None,
) -> TrackerState:
    """`update` with a USBL position fix z_n (None: the fix was lost) of covariance R
    (default: the filter's, eq. (8)), and re-acquisition: a tracker that gates out
    `reacquire_fixes` fixes in a row that agree with each other has lost the diver, and
    restarts from them."""
    m = None if z_n is None else PositionFix(z=z_n, R=measurement_noise(fp) if R is None else R)
    after = update(fp, s, t, m)
    if m is None:
        return after
    if after.n_accepted > s.n_accepted:
        return replace(after, gated=(), gated_run=0, gated_streak=0) if s.gated else after
    return _gated(fp, after, t, z_n)


def _gated(fp: FilterParams, s: TrackerState, t: float, z: np.ndarray) -> TrackerState:
    """Extend the run of gated fixes with (t, z); re-initialise once `reacquire_fixes` of
    them in a row lie on a line, or ANY_GATED_FACTOR times as many are gated in a row
    whatever they are (an R far below the sensor's makes no run look consistent)."""
    if len(s.gated) < 2:
        run = len(s.gated) + 1
    else:
        run = s.gated_run + 1 if _on_a_line(fp, *s.gated, (t, z)) else 2
    streak = s.gated_streak + 1
    n = fp.reacquire_fixes
    if n and (run >= n or streak >= ANY_GATED_FACTOR * n):
        return _reinitialised(fp, s, (t, z))
    return replace(s, gated=(*s.gated[-1:], (t, z)), gated_run=run, gated_streak=streak)


def _on_a_line(fp: FilterParams, a, b, c) -> bool:
    """Three fixes consistent with a constant velocity: the third's offset from the line
    through the first two passes the gate. e = z_c - z_b - rho (z_b - z_a), rho the ratio
    of the intervals, has covariance (1 + (1 + rho)^2 + rho^2) R."""
    rho = (c[0] - b[0]) / (b[0] - a[0])
    e = c[1] - b[1] - rho * (b[1] - a[1])
    scale = 1.0 + (1.0 + rho) ** 2 + rho * rho
    return float(np.sum(e * e / (scale * np.asarray(fp.r_diag)))) <= fp.gate_chi2


def _reinitialised(fp: FilterParams, s: TrackerState, c) -> TrackerState:
    """Restart at the last fix as at the first (velocity zero, the initial covariance),
    keeping the counts and an adaptive R's estimate (it is the sensor's, not the track's)."""
    fresh = initial_tracker(fp, c[1], c[0])
    return replace(
        fresh, n_accepted=s.n_accepted, n_rejected=s.n_rejected, n_missed=s.n_missed,
        last_nis=s.last_nis, n_reacquired=s.n_reacquired + 1, t_reacquired=c[0],
        window=s.window, r_hat=s.r_hat,
    )  # fmt: skip


def estimate_at(s: TrackerState, t: float) -> tuple[np.ndarray, np.ndarray]:
    """(p_t_hat, v_t_hat) predicted from the last measurement to time t with the CV model."""
    return s.x[:3] + s.x[3:] * (t - s.t), s.x[3:]


def covariance_diag_at(fp: FilterParams, s: TrackerState, t: float) -> np.ndarray:
    """diag of the covariance predicted to time t (6,), without forming the matrices."""
    dt = t - s.t
    d, c = np.diagonal(s.P), np.diagonal(s.P, 3)  # variances; position-velocity covariances
    pp, _, vv = accumulated_noise(fp.sigma_q**2, fp.sample_period, dt)
    var_p = d[:3] + 2.0 * dt * c + dt * dt * d[3:] + pp
    return np.concatenate((var_p, d[3:] + vv))

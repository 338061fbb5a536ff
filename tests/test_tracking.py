"""Diver Kalman filter, eq. (1)-(8)."""

import numpy as np
from filterpy.kalman import KalmanFilter
from scipy.stats import chi2

from sim.params import FilterParams
from sim.tracking import (
    H,
    covariance_diag_at,
    estimate_at,
    initial_tracker,
    measurement_noise,
    process_fix,
    process_noise,
    transition,
)

TS = 1.0


def test_process_noise_is_eq7():
    fp = FilterParams(sigma_q=0.3)
    I3 = np.eye(3)
    expected = np.block([[TS**2 / 4 * I3, TS / 2 * I3], [TS / 2 * I3, I3]]) * 0.3**2 * TS**2
    assert np.allclose(process_noise(fp, TS), expected, atol=1e-15)
    assert np.allclose(measurement_noise(fp), np.diag(fp.r_diag))


def plain_kf(x, P, zs, fp):
    """Textbook KF in plain numpy: x = F x, P = F P F' + Q; K = P H' (H P H' + R)^-1."""
    F, Q, R = transition(TS), process_noise(fp, TS), measurement_noise(fp)
    out = []
    for z in zs:
        x, P = F @ x, F @ P @ F.T + Q
        if z is not None:
            K = P @ H.T @ np.linalg.inv(H @ P @ H.T + R)
            x = x + K @ (z - H @ x)
            P = (np.eye(6) - K @ H) @ P
        out.append((x, P))
    return out


def fix_sequence(rng, n=60, miss_every=7):
    truth = np.array([5.0, 5.0, 20.0]) + np.outer(np.arange(1, n + 1), [0.1, 0.1, 0.0])
    return [
        None if k % miss_every == 3 else p + 0.4 * rng.normal(size=3) for k, p in enumerate(truth)
    ]


def test_filter_equals_plain_numpy_and_filterpy_class():
    fp = FilterParams(gate_chi2=1e6)
    rng = np.random.default_rng(3)
    zs = fix_sequence(rng)
    z0 = np.array([5.2, 4.9, 20.1])
    s = initial_tracker(fp, z0, 0.0)
    ref = plain_kf(s.x, s.P, zs, fp)
    kf = KalmanFilter(dim_x=6, dim_z=3)
    kf.x, kf.P, kf.F, kf.Q = s.x.copy(), s.P.copy(), transition(TS), process_noise(fp, TS)
    kf.H, kf.R = H.copy(), measurement_noise(fp)
    for k, z in enumerate(zs):
        s = process_fix(fp, s, (k + 1) * TS, z)
        kf.predict()
        kf.update(z)
        assert np.allclose(s.x, ref[k][0], atol=1e-10)
        assert np.allclose(s.P, ref[k][1], atol=1e-10)
        assert np.allclose(s.x, kf.x, atol=1e-10)
    assert s.n_missed == sum(z is None for z in zs)


def test_nees_is_consistent_when_tuned_to_the_truth():
    """Truth drawn from the model itself (1)-(2); the filter knows sigma_q and R: the mean
    NEES over Monte Carlo runs must lie in its two-sided 95 % chi-square interval."""
    sigma_q, sigma_z, runs, steps = 0.05, 0.4, 60, 80
    fp = FilterParams(
        sigma_q=sigma_q, r_diag=(sigma_z**2,) * 3, gate_chi2=1e6, p0_pos=sigma_z**2, p0_vel=0.04
    )
    F, Q = transition(TS), process_noise(fp, TS)
    chol_q = np.linalg.cholesky(Q + 1e-15 * np.eye(6))
    rng = np.random.default_rng(11)
    nees = np.zeros(steps)
    for _ in range(runs):
        x = np.concatenate((rng.normal(size=3), rng.normal(scale=0.2, size=3)))
        z0 = x[:3] + sigma_z * rng.normal(size=3)
        s = initial_tracker(fp, z0, 0.0)
        s = type(s)(np.concatenate((z0, x[3:] + 0.2 * rng.normal(size=3))), s.P, 0.0, 0.0)
        for k in range(steps):
            x = F @ x + chol_q @ rng.normal(size=6)
            s = process_fix(fp, s, (k + 1) * TS, x[:3] + sigma_z * rng.normal(size=3))
            e = x - s.x
            nees[k] += e @ np.linalg.solve(s.P, e)
    mean_nees = nees[20:].mean() / runs  # after the start-up transient
    lo, hi = chi2.ppf([0.025, 0.975], 6 * runs) / runs
    assert lo < mean_nees < hi, (lo, mean_nees, hi)


def test_gate_rejects_an_outlier_and_coasting_grows_the_covariance():
    fp = FilterParams()
    s = initial_tracker(fp, np.array([0.0, 0.0, 10.0]), 0.0)
    for k in range(1, 10):
        s = process_fix(fp, s, float(k), np.array([0.0, 0.0, 10.0]))
    outlier = process_fix(fp, s, 10.0, np.array([20.0, 0.0, 10.0]))
    assert outlier.n_rejected == 1 and outlier.t_last_fix == s.t_last_fix
    assert np.allclose(outlier.x[:3], [0.0, 0.0, 10.0], atol=1e-9)
    coasted = process_fix(fp, s, 10.0, None)
    assert np.all(np.diagonal(coasted.P) > np.diagonal(s.P))
    assert coasted.n_missed == 1


def test_covariance_diagonal_between_fixes_matches_the_full_propagation():
    fp = FilterParams()
    s = initial_tracker(fp, np.zeros(3), 0.0)
    s = process_fix(fp, s, 1.0, np.array([0.1, -0.2, 0.05]))
    dt = 0.37
    full = transition(dt) @ s.P @ transition(dt).T + process_noise(fp, dt)
    assert np.allclose(covariance_diag_at(fp, s, 1.0 + dt), np.diagonal(full), atol=1e-12)


def test_the_estimate_between_fixes_is_the_constant_velocity_prediction():
    fp = FilterParams()
    s = initial_tracker(fp, np.zeros(3), 0.0)
    for k in range(1, 6):
        s = process_fix(fp, s, float(k), np.array([0.2 * k, -0.1 * k, 0.0]))
    p, v = estimate_at(s, 5.4)
    assert np.allclose(p, s.x[:3] + 0.4 * s.x[3:]) and np.allclose(v, s.x[3:])
    assert v[0] > 0.1 and v[1] < -0.05  # it did learn the velocity

"""Inner loop, eq. (28)-(32), and the current observer (Section V-D)."""

import numpy as np

from sim.config import preset, with_changes
from sim.control import inner_loop
from sim.frames import quat_to_rot, rot_to_quat, rot_zyx
from sim.log import INDEX
from sim.observer import ObserverState, step_observer
from sim.params import Gains, VehicleParams
from sim.runner import run
from sim.vehicle import coriolis_matrix, damping_vector, restoring, rk4_step

VP = VehicleParams()
GAINS = Gains()


def test_velocity_error_decays_at_least_at_the_rate_of_eq32():
    """Exact model: M de/dt = -(K_d + D(nu_r)) e, so each axis decays at least at
    kd_bandwidth + d_lin/m, and V_d = e'Me/2 at least at 2 lambda_min(K_d + D(0)) /
    lambda_max(M)."""
    nu_d = np.array([0.3, -0.1, 0.15, 0.0, 0.0, 0.1])
    x = np.concatenate(([0, 0, 10.0], rot_to_quat(rot_zyx(0.05, -0.05, 0.3)), np.zeros(6)))
    x[7:] = nu_d + np.array([-0.3, 0.2, -0.2, 0.1, -0.1, 0.2])
    dt, m = 0.001, VP.m_diag
    axis_rate = GAINS.kd_bandwidth + np.asarray(VP.d_lin) / m
    k_d = GAINS.kd_bandwidth * m
    v_rate = 2 * np.min(k_d + np.asarray(VP.d_lin)) / np.max(m)
    e0 = x[7:] - nu_d
    v0 = 0.5 * e0 @ (m * e0)
    for k in range(1, 3001):
        tau = inner_loop(VP, GAINS, nu_d, x[7:], quat_to_rot(x[3:7]), np.zeros(6))
        x = rk4_step(VP.plant, x, tau, np.zeros(3), dt)
        e = x[7:] - nu_d
        t = k * dt
        floor = 1e-4  # tau is held over each step while g(eta) turns with the vehicle
        assert np.all(np.abs(e) <= np.abs(e0) * np.exp(-axis_rate * t) * 1.01 + floor)
        assert 0.5 * e @ (m * e) <= v0 * np.exp(-v_rate * t) * 1.01 + floor**2
    assert np.max(np.abs(e)) < 1e-4


def test_observer_model_rows_match_the_vehicle_model():
    """With zero gains the observer predicts dv_r/dt = M^-1 (tau - C nu - D nu - g)[:3]."""
    rng = np.random.default_rng(9)
    silent = Gains(observer_l1=0.01, observer_l2=0.0)
    for _ in range(20):
        R = rot_zyx(*rng.uniform(-0.5, 0.5, 3))
        v_r, omega, tau = rng.normal(size=3) * 0.4, rng.normal(size=3) * 0.3, rng.normal(size=6)
        s = ObserverState(v_r, np.zeros(3))
        dt = 1e-3
        # a DVL reading equal to the estimate makes the innovation zero
        nxt = step_observer(VP, silent, s, v_r.copy(), omega, R, tau, dt)
        nu = np.concatenate((v_r, omega))
        forces = tau - coriolis_matrix(VP, nu) @ nu - damping_vector(VP, nu) - restoring(VP, R)
        assert np.allclose((nxt.v_r_hat - v_r) / dt, forces[:3] / VP.m_diag[:3], atol=1e-10)


def current_error(log):
    est = log.data[: log.n, [INDEX[f"current_hat_{a}"] for a in "xyz"]]
    true = log.data[: log.n, [INDEX[f"current_{a}"] for a in "xyz"]]
    return log.column("t"), np.linalg.norm(est - true, axis=1)


def test_observer_converges_with_the_exact_model():
    params = with_changes(
        preset("paper").params,
        {"model_error": 0.0, "duration": 150.0, "current.v_n": (0.2, -0.15, 0.05)},
    )
    t, err = current_error(run(params))
    assert err[0] > 0.2
    assert err[t > 100].max() < 0.005
    assert err[t > 140].max() < err[(t > 60) & (t < 80)].max()  # still shrinking


def test_observer_error_stays_bounded_with_ten_percent_model_error():
    for seed in range(3):
        params = with_changes(preset("paper").params, {"seed": seed, "duration": 150.0})
        t, err = current_error(run(params))
        assert err[t > 60].max() < 0.05


def tracking_error(gains, nu_d_of, nu_d_dot_of, dt=0.002, t_end=6.0):
    """Exact model, nu_d(t) time-varying: the largest |nu_r - nu_d| over the last half."""
    x = np.concatenate(([0, 0, 10.0], rot_to_quat(rot_zyx(0.0, 0.0, 0.3)), nu_d_of(0.0)))
    worst = 0.0
    for k in range(int(t_end / dt)):
        t = k * dt
        tau = inner_loop(VP, gains, nu_d_of(t), x[7:], quat_to_rot(x[3:7]), nu_d_dot_of(t))
        x = rk4_step(VP.plant, x, tau, np.zeros(3), dt)
        if t > t_end / 2:
            worst = max(worst, float(np.abs(x[7:] - nu_d_of(t + dt)).max()))
    return worst


def test_the_m_nu_d_dot_feedforward_of_eq29_removes_the_lag_of_eq33():
    """(33) leaves a lag of about nu_d_dot / kd_bandwidth on a sinusoidal reference; the
    M nu_d_dot term of (29) removes it (a wrong sign would double it)."""
    amplitude, w = np.array([0.3, 0.2, 0.2, 0.05, 0.05, 0.2]), 1.5
    nu_d = lambda t: amplitude * np.sin(w * t)  # noqa: E731
    nu_d_dot = lambda t: amplitude * w * np.cos(w * t)  # noqa: E731
    without = tracking_error(GAINS, nu_d, nu_d_dot)
    with_ff = tracking_error(Gains(use_accel_feedforward=True), nu_d, nu_d_dot)
    assert without > 0.2 * amplitude.max() * w / GAINS.kd_bandwidth
    assert with_ff < 0.05 * without


def test_the_feedforward_rate_is_the_low_passed_rate_of_nu_d():
    """sim.control_kernel.filtered_rate: a ramp nu_d = a t gives a rate that approaches a as
    1 - (1 - dt/accel_filter_s)^k, and zero when the option is off."""
    from sim.control_kernel import filtered_rate

    def rate_of(params, nu_d, nu_d_prev, rate_prev, first):
        rate = np.empty(6)
        filtered_rate(params.gains.vector, params.dt, nu_d, nu_d_prev, rate_prev, first, rate)
        return rate

    params = with_changes(preset("paper").params, {"gains.use_accel_feedforward": True})
    slope = np.array([0.1, -0.2, 0.05, 0.0, 0.01, -0.3])
    nu_d_prev, rate = np.zeros(6), np.zeros(6)
    for k in range(400):
        nu_d = slope * k * params.dt
        rate = rate_of(params, nu_d, nu_d_prev, rate, k == 0)
        nu_d_prev = nu_d
    decay = (1.0 - params.dt / params.gains.accel_filter_s) ** 399
    assert np.allclose(rate, slope * (1.0 - decay), rtol=1e-9)
    off = preset("paper").params
    assert not rate_of(off, slope, nu_d_prev, rate, False).any()


def test_the_kernels_read_each_gain_by_its_own_name():
    """Gains.vector is in the order of sim.control_kernel's G_* names: every gain distinct,
    each name finds its own value (a swapped pair of gains would fail here)."""
    from sim import control_kernel as kernel

    gains = Gains(
        lambda_p=0.51, k_p=0.26, k_gamma=0.052, rho_gamma=2.1, k_gamma_tilde=2.2,
        qqt=(1.1, 1.6, 2.3), k_omega=1.3, kd_bandwidth=4.4, use_accel_feedforward=True,
        speed_limits=(0.71, 0.52, 0.73), accel_filter_s=0.55, observer_l1=2.1, observer_l2=0.11,
    )  # fmt: skip
    by_name = {
        "G_LAMBDA_P": 0.51, "G_K_P": 0.26, "G_K_GAMMA": 0.052, "G_RHO_GAMMA": 2.1,
        "G_K_GAMMA_TILDE": 2.2, "G_Q0": 1.1, "G_Q1": 1.6, "G_Q2": 2.3, "G_K_OMEGA": 1.3,
        "G_KD_BANDWIDTH": 4.4, "G_LIMIT_U": 0.71, "G_LIMIT_V": 0.52, "G_LIMIT_W": 0.73,
        "G_FEEDFORWARD": 1.0, "G_ACCEL_FILTER_S": 0.55, "G_OBSERVER_L1": 2.1,
        "G_OBSERVER_L2": 0.11,
    }  # fmt: skip
    assert len(gains.vector) == len(by_name)
    assert {name: float(gains.vector[getattr(kernel, name)]) for name in by_name} == by_name

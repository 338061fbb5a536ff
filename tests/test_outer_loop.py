"""Moving path following, eq. (11)-(20), in closed loop at the kinematic level (v_r = v_d)."""

import math

import numpy as np

from sim.control import outer_loop, path_lyapunov, saturate, saturate_integral
from sim.frames import rotvec_to_rot, wrap_angle
from sim.guidance import GuidanceState, circle_point, path_reference, site_gamma
from sim.params import Gains, GuidanceParams, HeadingMode, PositionMode

GAINS = Gains(speed_limits=(3.0, 3.0, 3.0))  # Proposition 1 has no speed limit
GP = GuidanceParams(site_rate_radius=0.0)  # the exact gamma_dot_d of Proposition 1
SITE = np.array(GP.site_n)


def guidance_at(gamma):
    zero = np.zeros(3)
    return GuidanceState(
        PositionMode.FOLLOW, HeadingMode.AUTO, gamma, zero, zero, zero, 0.0, zero, zero
    )


def test_saturation_integral_is_the_antiderivative():
    for k in (0.5, 1.0, 2.0):
        s = np.linspace(-3, 3, 61)
        h = 1e-6
        numeric = [(saturate_integral(k, x + h) - saturate_integral(k, x - h)) / (2 * h) for x in s]
        assert np.allclose(numeric, [saturate(k * x) for x in s], atol=1e-8)
        assert all(saturate_integral(k, x) >= 0 for x in s)


def test_gamma_d_rate_matches_a_finite_difference_and_stays_bounded_over_the_site():
    p_t, v_t = np.array([5.0, 5.0, 20.0]), np.array([0.1, 0.3, 0.0])
    h = 1e-4
    g_plus, _ = site_gamma(SITE, p_t + h * v_t, v_t, 0.0, 0.0)
    g_minus, _ = site_gamma(SITE, p_t - h * v_t, v_t, 0.0, 0.0)
    _, rate = site_gamma(SITE, p_t, v_t, 0.0, 0.0)
    assert math.isclose((g_plus - g_minus) / (2 * h), rate, rel_tol=1e-6)
    _, regularised = site_gamma(SITE, p_t, v_t, 0.0, 4.0)
    assert math.isclose(regularised, rate, rel_tol=0.05)  # far from the site: nearly exact
    for offset in np.linspace(-3, 3, 61):  # a diver swimming right over the site
        _, rate = site_gamma(SITE, SITE + np.array([offset, 0.01, 0.0]), v_t, 0.0, 4.0)
        assert abs(rate) <= np.linalg.norm(v_t) / (2 * 4.0) + 1e-12


def closed_loop(p0, gamma0, R0, omega, current, p_t0, v_t, dt=0.1, t_end=300.0):
    """RK4 on (p, gamma) with p_dot = R v_d + V_c (9a) and gamma_dot of (36); R_v turns at
    omega. The outer loop knows the current and the diver exactly (Proposition 1)."""
    R_step = rotvec_to_rot(omega * dt)

    def f(t, p, gamma, R):
        p_t = p_t0 + v_t * t
        ref = path_reference(GP, guidance_at(gamma), SITE, p_t, v_t)
        v_d, e_p, gamma_dot = outer_loop(GAINS, ref, p, R, current)
        return R @ v_d + current, gamma_dot, path_lyapunov(GAINS, e_p, ref.gamma_tilde)

    p, gamma, R, t = p0.copy(), gamma0, R0, 0.0
    values = []
    for _ in range(int(t_end / dt)):
        R_half = R @ rotvec_to_rot(omega * dt / 2)
        k1p, k1g, v = f(t, p, gamma, R)
        k2p, k2g, _ = f(t + dt / 2, p + dt / 2 * k1p, gamma + dt / 2 * k1g, R_half)
        k3p, k3g, _ = f(t + dt / 2, p + dt / 2 * k2p, gamma + dt / 2 * k2g, R_half)
        k4p, k4g, _ = f(t + dt, p + dt * k3p, gamma + dt * k3g, R @ R_step)
        values.append(v)
        p = p + dt / 6 * (k1p + 2 * k2p + 2 * k3p + k4p)
        gamma += dt / 6 * (k1g + 2 * k2g + 2 * k3g + k4g)
        R, t = R @ R_step, t + dt
    p_t = p_t0 + v_t * t
    gamma_d, _ = site_gamma(SITE, p_t, v_t, gamma, 0.0)
    p_d = p_t + circle_point(GP.r_safe, gamma)[0]
    return np.array(values), np.linalg.norm(p - p_d), wrap_angle(gamma - gamma_d)


def test_lyapunov_never_increases_and_errors_vanish_from_random_starts():
    rng = np.random.default_rng(21)
    for _ in range(12):
        p_t0 = rng.uniform(-10, 10, 3)
        p0 = p_t0 + rng.uniform(-15, 15, 3)
        gamma0 = rng.uniform(-math.pi, math.pi)
        R0 = rotvec_to_rot(rng.normal(size=3))
        omega = rng.normal(scale=0.1, size=3)
        v_t = rng.uniform(-0.15, 0.15, 3) * np.array([1, 1, 0.2])
        current = rng.uniform(-0.2, 0.2, 3)
        values, e_final, gamma_tilde_final = closed_loop(p0, gamma0, R0, omega, current, p_t0, v_t)
        assert np.all(np.diff(values) <= 1e-9), np.diff(values).max()
        assert values[-1] < 1e-4 * values[0]
        assert e_final < 0.02 and abs(gamma_tilde_final) < 0.02

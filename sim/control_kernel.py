"""The scalar loop's control stage, compiled (numba): outer loop (35)-(36), attitude loop
(21)/(26)/(34), inner loop (33) and thrust allocation, and the current observer (Section
V-D), written out in floats.

This is the scalar loop's only copy of the control law: `sim.control`'s functions,
`sim.vehicle.allocate` and `sim.observer.step_observer` call these kernels, so the
functions the tests prove (Lyapunov decrease, convergence, the moments kept under
saturation) are the code the loop runs. The batch engine (`sim.batch`) is the other copy,
along the runs in numpy; tests/test_batch.py checks that the two agree. In the loop,
`control_stage` is one call (10 µs against 43 µs for the same stage in Python floats and
numpy on 3-vectors).

The gains come as one float array, `Gains.vector`, indexed by the G_* names below; the
nominal model as `PlantCoefficients.columns` gives it (n, 1) columns.
"""

from __future__ import annotations

import math

import numpy as np

from sim.plant_kernel import forces, jit

(G_LAMBDA_P, G_K_P, G_K_GAMMA, G_RHO_GAMMA, G_K_GAMMA_TILDE, G_Q0, G_Q1, G_Q2, G_K_OMEGA,
 G_KD_BANDWIDTH, G_LIMIT_U, G_LIMIT_V, G_LIMIT_W, G_FEEDFORWARD, G_ACCEL_FILTER_S,
 G_OBSERVER_L1, G_OBSERVER_L2) = range(17)  # fmt: skip
# where control_stage's `out` holds e_p (3), R_e (3x3, by rows), nu_d (6), nu_d_dot (6),
# thrust (8) and tau (6)
E_P, R_E, NU_D, NU_D_DOT, THRUST, TAU, OUT_SIZE = 0, 3, 12, 18, 24, 32, 38


@jit
def _transposed_times(R, x, y, z):
    """R^T (x, y, z)."""
    return (
        R[0, 0] * x + R[1, 0] * y + R[2, 0] * z,
        R[0, 1] * x + R[1, 1] * y + R[2, 1] * z,
        R[0, 2] * x + R[1, 2] * y + R[2, 2] * z,
    )


@jit
def _limit(g, u, v, w):
    """Scale v_d down, keeping its direction, to the vehicle's surge/sway/heave limits.
    Beyond the paper: (35) alone is unbounded when its feed-forward is (a fast diver or
    current); the proof of Proposition 1 assumes no limit."""
    excess = max(abs(u) / g[G_LIMIT_U], abs(v) / g[G_LIMIT_V], abs(w) / g[G_LIMIT_W])
    if excess > 1.0:
        return u / excess, v / excess, w / excess
    return u, v, w


@jit
def outer_loop(g, R, p, p_d, c_hat, v_ff, dpd_dgamma, gamma_dot_d, gamma_tilde):
    """(v_d, e_p, gamma_dot) of eq. (35) and (36), with V_c replaced by its estimate.

    Evaluated in {N} and rotated once: sigma(x) depends on x through |x| only, so
    sigma(R^T x) = R^T sigma(x), and e_p^T R_v^T R_t dp/dgamma = (p - p_d)^T dp_d/dgamma.
    """
    d0, d1, d2 = p[0] - p_d[0], p[1] - p_d[1], p[2] - p_d[2]
    e_p = _transposed_times(R, d0, d1, d2)  # (13)
    k = g[G_K_P]
    root = math.sqrt(1.0 + (k / g[G_LAMBDA_P]) ** 2 * (d0 * d0 + d1 * d1 + d2 * d2))
    w0 = -k * d0 / root - c_hat[0] + v_ff[0]  # -lam sigma(k/lam e), (16), - V_c + feed-forward
    w1 = -k * d1 / root - c_hat[1] + v_ff[1]
    w2 = -k * d2 / root - c_hat[2] + v_ff[2]
    v_d = _limit(g, *_transposed_times(R, w0, w1, w2))  # (35)
    coupling = d0 * dpd_dgamma[0] + d1 * dpd_dgamma[1] + d2 * dpd_dgamma[2]
    x = g[G_K_GAMMA_TILDE] * gamma_tilde
    gamma_dot = gamma_dot_d - g[G_K_GAMMA] * (
        g[G_RHO_GAMMA] * (x / math.sqrt(1.0 + x * x)) - coupling
    )  # (36), sigma(x) = x / sqrt(1 + x^2)
    return v_d, e_p, gamma_dot


@jit
def attitude_error(g, R, R_d, R_e):
    """R_e = R_v^T R_d into R_e (3, 3), eq. (21); returns V_Theta = tr((I - R_e) Q Q^T),
    eq. (23)/(26), Q Q^T diagonal."""
    for i in range(3):
        for j in range(3):
            R_e[i, j] = R[0, i] * R_d[0, j] + R[1, i] * R_d[1, j] + R[2, i] * R_d[2, j]
    return g[G_Q0] * (1.0 - R_e[0, 0]) + g[G_Q1] * (1.0 - R_e[1, 1]) + g[G_Q2] * (1.0 - R_e[2, 2])


@jit
def attitude_loop(g, R_e):
    """omega_d = K_omega S^{-1}(R_e Q Q^T - Q Q^T R_e^T), eq. (25) / (34).

    With Q Q^T = diag(q), A = R_e Q Q^T has A_ij = R_e,ij q_j and S^{-1}(A - A^T) =
    (A_21 - A_12, A_02 - A_20, A_10 - A_01).
    """
    q0, q1, q2, k = g[G_Q0], g[G_Q1], g[G_Q2], g[G_K_OMEGA]
    return (
        k * (R_e[2, 1] * q1 - R_e[1, 2] * q2),
        k * (R_e[0, 2] * q2 - R_e[2, 0] * q0),
        k * (R_e[1, 0] * q0 - R_e[0, 1] * q1),
    )


@jit
def inner_loop(g, m, d_lin, d_quad, net, arm, nu_d, nu_r_hat, R, nu_d_dot, tau):
    """tau = -K_d e_d [+ M nu_d_dot] + D(nu_r) nu_d + C(nu_r) nu_r + g(eta), eq. (29) / (33),
    into tau (6,), with the nominal model.

    The restoring term g(eta) of the nominal model is added (the paper's (10) has none; the
    plant does). K_d = kd_bandwidth diag(M): each axis of e_d decays at least at
    kd_bandwidth + D/M, eq. (31)-(32).
    """
    model = forces(m, d_lin, d_quad, net[0], arm, 0, *_six(nu_r_hat), *_six(nu_d),
                   R[2, 0], R[2, 1], R[2, 2])  # fmt: skip
    feedforward = g[G_FEEDFORWARD] != 0.0
    for i in range(6):
        tau[i] = model[i] - g[G_KD_BANDWIDTH] * m[i, 0] * (nu_r_hat[i] - nu_d[i])
        if feedforward:
            tau[i] = tau[i] + m[i, 0] * nu_d_dot[i]


@jit
def _six(a):
    return a[0], a[1], a[2], a[3], a[4], a[5]


@jit
def _limit_ratio(f, f_max, f_min):
    return max(f.max() / f_max, f.min() / f_min, 0.0)


@jit
def allocate(pinv, B, f_max, f_min, tau, f, applied):
    """Thrust allocation f = B^+ tau within the thruster limits, into f (8,) and the applied
    wrench B f into applied (6,); returns the saturation ratio (>= 0) of the commanded thrusts
    to their limits: above 1 the command was cut.

    When a thruster would pass its limit, the moments are kept and only the forces are
    scaled down (attitude first: the restoring moment alone cannot hold the vehicle level
    against Munk moments); if the moments alone are infeasible they are scaled too.
    """
    n = f.shape[0]
    f_moment = np.empty(n)
    for i in range(n):
        f[i] = 0.0
        f_moment[i] = 0.0
        for j in range(6):
            f[i] += pinv[i, j] * tau[j]
            if j >= 3:
                f_moment[i] += pinv[i, j] * tau[j]
    ratio = _limit_ratio(f, f_max, f_min)
    if ratio > 1.0:
        moment_ratio = _limit_ratio(f_moment, f_max, f_min)
        if moment_ratio >= 1.0:
            for i in range(n):
                f[i] = f_moment[i] / moment_ratio
        else:
            scale = 1.0  # the largest share of the forces every thruster has room for
            for i in range(n):
                f_force = f[i] - f_moment[i]
                if f_force > 0.0:
                    scale = min(scale, (f_max - f_moment[i]) / f_force)
                elif f_force < 0.0:
                    scale = min(scale, (f_min - f_moment[i]) / f_force)
            for i in range(n):
                f[i] = f_moment[i] + scale * (f[i] - f_moment[i])
    for j in range(6):
        applied[j] = 0.0
        for i in range(n):
            applied[j] += B[j, i] * f[i]
    return ratio


@jit
def filtered_rate(g, dt, nu_d, nu_d_prev, nu_d_dot_prev, first, nu_d_dot):
    """nu_d_dot for the M nu_d_dot term of (29), into nu_d_dot (6,), low-passed with
    accel_filter_s: nu_d jumps at each fix (the diver estimate does), and a raw finite
    difference would kick tau. Zero without the term, and at the first step."""
    filtered = g[G_FEEDFORWARD] != 0.0 and not first
    rate = dt / g[G_ACCEL_FILTER_S]
    for i in range(6):
        raw = (nu_d[i] - nu_d_prev[i]) / dt
        nu_d_dot[i] = nu_d_dot_prev[i] + rate * (raw - nu_d_dot_prev[i]) if filtered else 0.0


@jit
def control_stage(
    g, m, d_lin, d_quad, net, arm, pinv, B, f_max, f_min, dt,
    p, R, dvl_b, omega_b, c_hat, p_d, v_ff, dpd_dgamma, gamma_dot_d, gamma_tilde,
    follow, psi_ref, nu_d_prev, nu_d_dot_prev, first, out,
):  # fmt: skip
    """sim.loop.control: outer loop (35)-(36), attitude loop (21)/(34) to R_d = R_z(psi_ref)
    (roll and pitch references zero), inner loop (33) on the DVL and the current estimate,
    allocation. Writes `out` (the layout above); returns (gamma_dot, V_Theta, ratio)."""
    v_d, e_p, gamma_dot = outer_loop(g, R, p, p_d, c_hat, v_ff, dpd_dgamma, gamma_dot_d,
                                     gamma_tilde)  # fmt: skip
    if not follow:
        gamma_dot = 0.0
    c, s = math.cos(psi_ref), math.sin(psi_ref)
    R_d = np.array(((c, -s, 0.0), (s, c, 0.0), (0.0, 0.0, 1.0)))
    R_e = out[R_E:NU_D].reshape((3, 3))
    v_theta = attitude_error(g, R, R_d, R_e)
    omega_d = attitude_loop(g, R_e)
    nu_d, nu_d_dot, nu_r_hat = out[NU_D:NU_D_DOT], out[NU_D_DOT:THRUST], np.empty(6)
    water = _transposed_times(R, c_hat[0], c_hat[1], c_hat[2])
    for i in range(3):
        out[E_P + i] = e_p[i]
        nu_d[i], nu_d[3 + i] = v_d[i], omega_d[i]
        nu_r_hat[i], nu_r_hat[3 + i] = dvl_b[i] - water[i], omega_b[i]
    filtered_rate(g, dt, nu_d, nu_d_prev, nu_d_dot_prev, first, nu_d_dot)
    tau_cmd = np.empty(6)
    inner_loop(g, m, d_lin, d_quad, net, arm, nu_d, nu_r_hat, R, nu_d_dot, tau_cmd)
    ratio = allocate(pinv, B, f_max, f_min, tau_cmd, out[THRUST:TAU], out[TAU:OUT_SIZE])
    return gamma_dot, v_theta, ratio


@jit
def observer_step(g, m, m_inv, d_lin, d_quad, net, arm, v_r_hat, c_hat, v_ground_b, omega_b,
                  R, tau, dt, out):  # fmt: skip
    """One forward-Euler step of the current observer (sim.observer), into out (6,): v_r_hat
    then V_c_hat. With the nominal model's f_model of (10) and the innovation
    y~ = v_g - v_r_hat - R^T V_c_hat:
        d v_r_hat / dt = f_model(v_r_hat, omega, tau) + l1 y~,  d V_c_hat / dt = l2 R y~.
    """
    u, v, w = v_r_hat[0], v_r_hat[1], v_r_hat[2]
    p, q, r = omega_b[0], omega_b[1], omega_b[2]
    f = forces(m, d_lin, d_quad, net[0], arm, 0, u, v, w, p, q, r, u, v, w, p, q, r,
               R[2, 0], R[2, 1], R[2, 2])  # fmt: skip
    f1 = m_inv[0, 0] * (tau[0] - f[0])  # (10)
    f2 = m_inv[1, 0] * (tau[1] - f[1])
    f3 = m_inv[2, 0] * (tau[2] - f[2])
    c1, c2, c3 = c_hat[0], c_hat[1], c_hat[2]
    water = _transposed_times(R, c1, c2, c3)  # R^T V_c_hat
    y1 = v_ground_b[0] - u - water[0]  # y~
    y2 = v_ground_b[1] - v - water[1]
    y3 = v_ground_b[2] - w - water[2]
    l1, l2 = g[G_OBSERVER_L1] * dt, g[G_OBSERVER_L2] * dt
    out[0] = u + dt * f1 + l1 * y1
    out[1] = v + dt * f2 + l1 * y2
    out[2] = w + dt * f3 + l1 * y3
    out[3] = c1 + l2 * (R[0, 0] * y1 + R[0, 1] * y2 + R[0, 2] * y3)  # V_c_hat += l2 R y~ dt
    out[4] = c2 + l2 * (R[1, 0] * y1 + R[1, 1] * y2 + R[1, 2] * y3)
    out[5] = c3 + l2 * (R[2, 0] * y1 + R[2, 1] * y2 + R[2, 2] * y3)

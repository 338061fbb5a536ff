"""SO(3) attitude set-point regulation, eq. (21)-(27)."""

import numpy as np
from scipy.linalg import expm
from scipy.spatial.transform import Rotation

from sim.control import attitude_error, attitude_loop
from sim.frames import rotvec_to_rot, skew, vee
from sim.params import Gains

GAINS = Gains()


def test_error_function_has_its_minimum_at_identity_and_derivative_24():
    """e_Theta >= 0 with 0 only at R_e = I, and de/dt = -S^-1(R_e QQ' - QQ' R_e')' omega."""
    rng = np.random.default_rng(5)
    for R in Rotation.random(100, random_state=2).as_matrix():
        _, v = attitude_error(GAINS, np.eye(3), R)
        assert v > 0.0
        omega = rng.normal(size=3)
        h = 1e-6
        R_plus = expm(-skew(omega) * h) @ R  # (22): dR_e/dt = -S(omega) R_e
        R_minus = expm(skew(omega) * h) @ R
        numeric = (
            attitude_error(GAINS, np.eye(3), R_plus)[1]
            - attitude_error(GAINS, np.eye(3), R_minus)[1]
        ) / (2 * h)
        A = R @ GAINS.qqt_matrix
        assert np.isclose(numeric, -vee(A - A.T) @ omega, atol=1e-6)
    assert attitude_error(GAINS, np.eye(3), np.eye(3))[1] == 0.0


def test_lyapunov_decreases_and_attitude_converges_from_200_random_starts():
    """Kinematic loop dR_v/dt = R_v S(omega_d) with (25): V_Theta never increases, R_e -> I."""
    dt, steps = 0.05, 1200
    starts = Rotation.random(200, random_state=7).as_matrix()
    targets = Rotation.random(200, random_state=8).as_matrix()
    for R_v, R_d in zip(starts, targets, strict=True):
        R_e, v = attitude_error(GAINS, R_v, R_d)
        for _ in range(steps):
            omega = attitude_loop(GAINS, R_e)
            R_v = R_v @ rotvec_to_rot(omega * dt)
            R_e, v_next = attitude_error(GAINS, R_v, R_d)
            assert v_next <= v + 1e-12
            v = v_next
        angle = np.arccos(np.clip((np.trace(R_e) - 1) / 2, -1, 1))
        assert angle < 1e-3, angle


def test_local_exponential_rate():
    """Near R_e = I, omega_d = K (tr(QQ') I - QQ') theta: a small yaw error decays at
    k_omega (q1 + q2) per second."""
    R_d = Rotation.from_euler("z", 0.01).as_matrix()
    R_v = np.eye(3)
    dt, t_end = 0.001, 1.0
    for _ in range(int(t_end / dt)):
        R_e, _ = attitude_error(GAINS, R_v, R_d)
        R_v = R_v @ rotvec_to_rot(attitude_loop(GAINS, R_e) * dt)
    remaining = Rotation.from_matrix(R_v.T @ R_d).magnitude() / 0.01
    rate = GAINS.k_omega * (GAINS.qqt[0] + GAINS.qqt[1])
    assert np.isclose(remaining, np.exp(-rate * t_end), rtol=1e-2)

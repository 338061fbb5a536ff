"""Rotation helpers against each other and against scipy."""

import numpy as np
from scipy.linalg import expm
from scipy.spatial.transform import Rotation

from sim.frames import (
    euler_zyx,
    quat_rate,
    quat_to_rot,
    rot_to_quat,
    rot_zyx,
    rotvec_to_rot,
    skew,
    vee,
)


def test_skew_vee_and_cross():
    rng = np.random.default_rng(0)
    for _ in range(20):
        a, b = rng.normal(size=3), rng.normal(size=3)
        assert np.allclose(skew(a) @ b, np.cross(a, b))
        assert np.allclose(vee(skew(a)), a)


def test_euler_and_quaternion_round_trips_match_scipy():
    for R_s in Rotation.random(50, random_state=1):
        R = R_s.as_matrix()
        q = rot_to_quat(R)
        assert np.allclose(quat_to_rot(q), R, atol=1e-12)
        psi, theta, phi = R_s.as_euler("ZYX")
        assert np.allclose(rot_zyx(phi, theta, psi), R, atol=1e-12)
        assert np.allclose(euler_zyx(R), [phi, theta, psi], atol=1e-9)


def test_quaternion_rate_is_the_body_form_of_9b():
    """dR/dt = R S(omega): a finite difference of quat_to_rot along quat_rate."""
    q = rot_to_quat(rot_zyx(0.3, -0.2, 1.1))
    omega = np.array([0.2, -0.5, 0.9])
    h = 1e-6
    R_dot = quat_to_rot(q + h * quat_rate(q, omega)) - quat_to_rot(q - h * quat_rate(q, omega))
    assert np.allclose(R_dot / (2 * h), quat_to_rot(q) @ skew(omega), atol=1e-8)


def test_rodrigues_matches_the_matrix_exponential():
    rng = np.random.default_rng(4)
    for _ in range(20):
        phi = rng.normal(size=3)
        assert np.allclose(rotvec_to_rot(phi), expm(skew(phi)), atol=1e-12)

"""Frame conventions, stated once.

{N}: inertial North-East-Down, metres, depth positive. {B}: body x forward, y starboard,
z down, origin at the centre of gravity. Angles are radians inside the simulation.

Rotation matrices R_nb map body vectors to {N}: v_n = R_nb @ v_b. With body angular
velocity omega_b the kinematics are dR_nb/dt = R_nb S(omega_b). (The paper's eq. (9b)
prints S(omega) R_v; that form holds for an inertial omega. Its eq. (22) for the error
R_e = R_v^T R_d, dR_e/dt = -S(omega) R_e, follows from the body form used here.)
"""

from __future__ import annotations

import math

import numpy as np

Vec = np.ndarray


def skew(a: Vec) -> np.ndarray:
    """S(a), the skew-symmetric matrix with S(a) b = a x b (paper, Notation)."""
    return np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])


def vee(A: np.ndarray) -> np.ndarray:
    """S^{-1}(A) for a skew-symmetric A: the vector a with S(a) = A."""
    return np.array([A[2, 1], A[0, 2], A[1, 0]])


def rot_zyx(phi: float, theta: float, psi: float) -> np.ndarray:
    """R_nb from Fossen's zyx Euler angles (roll phi, pitch theta, yaw psi)."""
    cphi, sphi = math.cos(phi), math.sin(phi)
    cth, sth = math.cos(theta), math.sin(theta)
    cpsi, spsi = math.cos(psi), math.sin(psi)
    return np.array(
        [
            [cpsi * cth, -spsi * cphi + cpsi * sth * sphi, spsi * sphi + cpsi * cphi * sth],
            [spsi * cth, cpsi * cphi + sphi * sth * spsi, -cpsi * sphi + sth * spsi * cphi],
            [-sth, cth * sphi, cth * cphi],
        ]
    )


def rot_z(psi: float) -> np.ndarray:
    """R_nb of a pure yaw psi (= rot_zyx(0, 0, psi))."""
    c, s = math.cos(psi), math.sin(psi)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def euler_zyx(R: np.ndarray) -> np.ndarray:
    """(phi, theta, psi) of R_nb, the inverse of rot_zyx away from theta = +-pi/2."""
    theta = -math.asin(max(-1.0, min(1.0, R[2, 0])))
    return np.array([math.atan2(R[2, 1], R[2, 2]), theta, math.atan2(R[1, 0], R[0, 0])])


def quat_to_rot(q: Vec) -> np.ndarray:
    """R_nb of a unit quaternion q = (w, x, y, z)."""
    w, x, y, z = q.tolist()
    return np.array(
        (
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        )
    ).reshape(3, 3)  # fmt: skip


def rot_to_quat(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z), w >= 0, of a rotation matrix (Shepperd's method)."""
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = np.asarray(R).tolist()
    tr = r00 + r11 + r22
    candidates = [tr, r00, r11, r22]
    k = candidates.index(max(candidates))  # the first largest, as np.argmax
    if k == 0:
        s = 2.0 * math.sqrt(1.0 + tr)
        q = [0.25 * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s]
    elif k == 1:
        s = 2.0 * math.sqrt(1.0 + r00 - r11 - r22)
        q = [(r21 - r12) / s, 0.25 * s, (r01 + r10) / s, (r02 + r20) / s]
    elif k == 2:
        s = 2.0 * math.sqrt(1.0 + r11 - r00 - r22)
        q = [(r02 - r20) / s, (r01 + r10) / s, 0.25 * s, (r12 + r21) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + r22 - r00 - r11)
        q = [(r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, 0.25 * s]
    q = np.array(q)
    return q if q[0] >= 0 else -q


def quat_rate(q: Vec, omega_b: Vec) -> np.ndarray:
    """dq/dt = q (x) (0, omega_b) / 2, the quaternion form of dR_nb/dt = R_nb S(omega_b)."""
    w, x, y, z = q
    p, r1, r2 = omega_b
    return 0.5 * np.array(
        [
            -x * p - y * r1 - z * r2,
            w * p + y * r2 - z * r1,
            w * r1 + z * p - x * r2,
            w * r2 + x * r1 - y * p,
        ]
    )


def wrap_angle(a: float) -> float:
    """Angle wrapped to [-pi, pi)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def rotvec_to_rot(phi: Vec) -> np.ndarray:
    """exp(S(phi)) by Rodrigues' formula: the rotation of angle |phi| about phi."""
    angle = math.sqrt(float(phi @ phi))
    if angle < 1e-12:
        return np.eye(3) + skew(phi)
    K = skew(phi / angle)
    return np.eye(3) + math.sin(angle) * K + (1.0 - math.cos(angle)) * (K @ K)

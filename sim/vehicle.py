"""The 6-DOF vehicle, paper eq. (9)-(10), in Fossen's notation (Fossen 2011, ch. 6-8).

Plant state x (13,):
    x[0:3]   p_n    position in {N}, m
    x[3:7]   q_nb   unit quaternion (w, x, y, z) of R_nb
    x[7:10]  v_r    body linear velocity relative to the water, m/s
    x[10:13] omega  body angular velocity, rad/s

The current V_c (inertial, irrotational) enters through eq. (9a). Beyond the paper's eq. (10),
the plant includes the restoring forces g(eta) (the BlueROV2 is 2 N buoyant); the inner loop
compensates the nominal g.
"""

from __future__ import annotations

import functools

import numpy as np

from sim.frames import skew
from sim.params import PlantCoefficients, VehicleParams


def coriolis_matrix(vp: VehicleParams, nu_r: np.ndarray) -> np.ndarray:
    """C(nu_r) = C_RB + C_A as a matrix (Fossen 2011 eq. 6.43 and 6.55, r_g = 0).

    An independent route to the C(nu) nu of `model_forces`, used by the tests.
    """
    v, w = nu_r[:3], nu_r[3:]
    c_rb = np.zeros((6, 6))
    c_rb[:3, 3:] = -vp.mass * skew(v)
    c_rb[3:, :3] = -vp.mass * skew(v)
    c_rb[3:, 3:] = -skew(np.asarray(vp.inertia) * w)
    a = np.asarray(vp.added_mass)
    a1, a2 = a[:3] * v, a[3:] * w
    c_a = np.zeros((6, 6))
    c_a[:3, 3:] = -skew(a1)
    c_a[3:, :3] = -skew(a1)
    c_a[3:, 3:] = -skew(a2)
    return c_rb + c_a


def damping_vector(vp: VehicleParams, nu_r: np.ndarray) -> np.ndarray:
    """D(nu_r) nu_r with D(nu_r) = diag(d_lin) + diag(d_quad) |nu_r| (numpy, for the tests)."""
    return (vp.d_lin_array + vp.d_quad_array * np.abs(nu_r)) * nu_r


def restoring(vp: VehicleParams, R_nb: np.ndarray) -> np.ndarray:
    """g(eta) = -[(W - B) R^T e_z; (W r_g - B r_b) x R^T e_z] (Fossen eq. 4.6) with numpy: an
    independent route to the g(eta) of `model_forces`, used by the tests."""
    down_b = R_nb[2]
    return -np.concatenate(((vp.weight - vp.buoyancy) * down_b, np.cross(vp.restoring_arm, down_b)))


def model_forces(
    pc: PlantCoefficients, nu: list[float], down_b: list[float], nu_damped: list[float]
) -> list[float]:
    """C(nu) nu + D(nu) nu_damped + g(eta), the model terms of eq. (10) plus restoring forces.

    The plant in floats (`derivative`, nu_damped = nu) calls it; `sim.plant_kernel.forces`
    repeats it operation for operation for the compiled plant, inner loop (29)/(33)
    (nu_damped = nu_d) and current observer, with the true or the nominal coefficients.
    C(nu) nu = [w x (M_v v); v x (M_v v) + w x (M_w w)] for a diagonal M
    (r_g = 0; m v x v = 0 lets M_v stand for A_v); D(nu) = diag(d_lin) + diag(d_quad) |nu|;
    g(eta) = -[(W - B) d; (W r_g - B r_b) x d] with weight at r_g = 0, buoyancy at r_b and
    d = R^T e_z, the {N} down axis seen in {B} (Fossen eq. 4.6). Written out in floats: on
    6 numbers this is about 5x faster than numpy. The tests check it against
    `coriolis_matrix`, `damping_vector` and `restoring`.
    """
    u, v, w, p, q, r = nu
    n1, n2, n3, n4, n5, n6 = nu_damped
    m1, m2, m3, m4, m5, m6 = pc.m
    a1, a2, a3, b1, b2, b3 = m1 * u, m2 * v, m3 * w, m4 * p, m5 * q, m6 * r
    (l1, l2, l3, l4, l5, l6), (k1, k2, k3, k4, k5, k6) = pc.d_lin, pc.d_quad
    dx, dy, dz = down_b
    nw = pc.net_weight
    gx, gy, gz = pc.moment_arm
    return [
        q * a3 - r * a2 + (l1 + k1 * abs(u)) * n1 - nw * dx,
        r * a1 - p * a3 + (l2 + k2 * abs(v)) * n2 - nw * dy,
        p * a2 - q * a1 + (l3 + k3 * abs(w)) * n3 - nw * dz,
        v * a3 - w * a2 + q * b3 - r * b2 + (l4 + k4 * abs(p)) * n4 + gz * dy - gy * dz,
        w * a1 - u * a3 + r * b1 - p * b3 + (l5 + k5 * abs(q)) * n5 + gx * dz - gz * dx,
        u * a2 - v * a1 + p * b2 - q * b1 + (l6 + k6 * abs(r)) * n6 + gy * dx - gx * dy,
    ]


def derivative(
    pc: PlantCoefficients, x: list[float], tau: list[float], current_n: list[float]
) -> list[float]:
    """dx/dt of the plant, eq. (9a), (9b) (body form) and (10) plus g(eta), in floats: the
    reference of the compiled step `rk4_step` runs (tests/test_vehicle.py: the same bits)."""
    _px, _py, _pz, qw, qx, qy, qz, u, v, w, p, q, r = x
    # R_nb from the quaternion
    r00 = 1 - 2 * (qy * qy + qz * qz)
    r01 = 2 * (qx * qy - qw * qz)
    r02 = 2 * (qx * qz + qw * qy)
    r10 = 2 * (qx * qy + qw * qz)
    r11 = 1 - 2 * (qx * qx + qz * qz)
    r12 = 2 * (qy * qz - qw * qx)
    r20 = 2 * (qx * qz - qw * qy)
    r21 = 2 * (qy * qz + qw * qx)
    r22 = 1 - 2 * (qx * qx + qy * qy)
    nu = x[7:]
    f1, f2, f3, f4, f5, f6 = model_forces(pc, nu, [r20, r21, r22], nu)
    i1, i2, i3, i4, i5, i6 = pc.m_inv
    return [
        r00 * u + r01 * v + r02 * w + current_n[0],  # (9a): p_dot = R v_r + V_c
        r10 * u + r11 * v + r12 * w + current_n[1],
        r20 * u + r21 * v + r22 * w + current_n[2],
        0.5 * (-qx * p - qy * q - qz * r),  # (9b): q_dot = q (x) (0, omega) / 2
        0.5 * (qw * p + qy * r - qz * q),
        0.5 * (qw * q + qz * p - qx * r),
        0.5 * (qw * r + qx * q - qy * p),
        i1 * (tau[0] - f1),  # (10): nu_dot = M^-1 (tau - C nu - D nu - g)
        i2 * (tau[1] - f2),
        i3 * (tau[2] - f3),
        i4 * (tau[3] - f4),
        i5 * (tau[4] - f5),
        i6 * (tau[5] - f6),
    ]


def rk4_step(
    pc: PlantCoefficients, x: np.ndarray, tau: np.ndarray, current_n: np.ndarray, dt: float
) -> np.ndarray:
    """One classical Runge-Kutta step of `derivative` with tau and V_c held; the quaternion is
    renormalised so that R_nb stays in SO(3). Compiled: `sim.plant_kernel` with B = 1."""
    x1 = _compiled_rk4()(
        x.reshape(13, 1), tau.reshape(6, 1), current_n.reshape(3, 1), np.array([dt]), *pc.columns
    )
    return x1.reshape(13)


@functools.cache
def _compiled_rk4():
    """sim.plant_kernel's kernel, imported by the first step: numba's import (0.2 s, 63 MB)
    is spared to a process that never steps, such as the console's front."""
    from sim.plant_kernel import rk4_kernel

    return rk4_kernel


def allocate(vp: VehicleParams, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Thrust allocation f = B^+ tau within the thruster limits, moments first
    (`sim.control_kernel.allocate`). Returns (thruster forces f (8,), applied wrench B f (6,),
    saturation ratio >= 0 of the commanded thrusts to their limits; above 1 the command was
    cut)."""
    from sim.control import kernels

    f, applied = np.empty(8), np.empty(6)
    ratio = kernels().allocate(vp.allocation_pinv, vp.allocation, vp.thruster_max_n,
                               vp.thruster_min_n, np.asarray(tau, float), f, applied)  # fmt: skip
    return f, applied, ratio


def kinetic_energy(vp: VehicleParams, nu_r: np.ndarray) -> float:
    """T = nu_r^T M nu_r / 2."""
    return 0.5 * float(nu_r @ (vp.m_diag * nu_r))

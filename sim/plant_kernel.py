"""The plant's RK4 step, eq. (9)-(10) plus g(eta), compiled (numba): one loop over B runs.

Both engines step the plant here: the scalar loop (`sim.vehicle.rk4_step`, B = 1, where it
takes 5 µs against 27 µs in Python floats, 13 % of a step) and the batch engine (`sim.batch`).
`sim.vehicle.derivative` is the same model in Python floats, in the same order of
operations: tests/test_vehicle.py checks that an RK4 step on it gives the kernel's bits.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numba
import numpy as np

if TYPE_CHECKING:
    from sim.params import PlantCoefficients


def columns(plants: Sequence[PlantCoefficients]) -> tuple[np.ndarray, ...]:
    """(m, m_inv, d_lin, d_quad, net, arm) of B plants as `rk4_kernel` takes them: each
    plant's `PlantCoefficients.columns` side by side, (n, B) arrays and net (B,)."""
    per_plant = (pc.columns for pc in plants)
    return tuple(np.concatenate(parts, axis=-1) for parts in zip(*per_plant, strict=True))


def jit(fn):
    """numba.njit(cache=True): compiled once, then loaded from __pycache__ next to this file
    or, where that is read-only, from the user's cache (~/.cache/numba, NUMBA_CACHE_DIR). With
    no writable cache directory at all numba raises; then compile in each process instead."""
    try:
        return numba.njit(cache=True)(fn)
    except RuntimeError:  # "cannot cache function ...: no locator available for file ..."
        return numba.njit(fn)


@jit
def rk4_kernel(x, tau, current, dt, m, m_inv, d_lin, d_quad, net, arm):
    """x (13, B) after one classical RK4 step dt (B,) of each run, with tau (6, B) and V_c
    (3, B) held; the quaternion renormalised so that R_nb stays in SO(3). Plant
    coefficients as `columns` gives them."""
    x1 = np.empty(x.shape)  # float64 whatever x holds
    k = np.empty((4, 13))  # k1..k4 of one run
    xs = np.empty(13)  # where the next derivative is taken
    for b in range(x.shape[1]):
        for i in range(13):
            xs[i] = x[i, b]
        for j in range(4):
            _derivative(xs, tau, current, m, m_inv, d_lin, d_quad, net[b], arm, b, k[j])
            a = dt[b] if j == 2 else 0.5 * dt[b]  # x + h k1, x + h k2, x + dt k3
            for i in range(13):
                xs[i] = x[i, b] + a * k[j, i]
        s = dt[b] / 6.0
        for i in range(13):
            x1[i, b] = x[i, b] + s * (k[0, i] + 2.0 * (k[1, i] + k[2, i]) + k[3, i])
        qw, qx, qy, qz = x1[3, b], x1[4, b], x1[5, b], x1[6, b]
        norm = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        x1[3, b], x1[4, b], x1[5, b], x1[6, b] = qw / norm, qx / norm, qy / norm, qz / norm
    return x1


@jit
def _derivative(x, tau, cur, m, m_inv, dl, dq, nw, arm, b, out):
    """sim.vehicle.derivative (model_forces with nu_damped = nu) at x (13,) for run b (the
    column of the (n, B) arguments), into out (13,): (9a), (9b) and (10) plus g(eta)."""
    qw, qx, qy, qz = x[3], x[4], x[5], x[6]
    u, v, w, p, q, r = x[7], x[8], x[9], x[10], x[11], x[12]
    # R_nb from the quaternion; its last row is d = R^T e_z, the {N} down axis in {B}
    r00 = 1 - 2 * (qy * qy + qz * qz)
    r01 = 2 * (qx * qy - qw * qz)
    r02 = 2 * (qx * qz + qw * qy)
    r10 = 2 * (qx * qy + qw * qz)
    r11 = 1 - 2 * (qx * qx + qz * qz)
    r12 = 2 * (qy * qz - qw * qx)
    dx = 2 * (qx * qz - qw * qy)
    dy = 2 * (qy * qz + qw * qx)
    dz = 1 - 2 * (qx * qx + qy * qy)
    out[0] = r00 * u + r01 * v + r02 * w + cur[0, b]  # (9a): p_dot = R v_r + V_c
    out[1] = r10 * u + r11 * v + r12 * w + cur[1, b]
    out[2] = dx * u + dy * v + dz * w + cur[2, b]
    out[3] = 0.5 * (-qx * p - qy * q - qz * r)  # (9b): q_dot = q (x) (0, omega) / 2
    out[4] = 0.5 * (qw * p + qy * r - qz * q)
    out[5] = 0.5 * (qw * q + qz * p - qx * r)
    out[6] = 0.5 * (qw * r + qx * q - qy * p)
    f = forces(m, dl, dq, nw, arm, b, u, v, w, p, q, r, u, v, w, p, q, r, dx, dy, dz)
    for i in range(6):  # (10): nu_dot = M^-1 (tau - C nu - D nu - g)
        out[7 + i] = m_inv[i, b] * (tau[i, b] - f[i])


@jit
def forces(m, dl, dq, nw, arm, b, u, v, w, p, q, r, n1, n2, n3, n4, n5, n6, dx, dy, dz):
    """sim.vehicle.model_forces for run b: C(nu) nu + D(nu) nu_damped + g(eta) with
    nu = (u, v, w, p, q, r), nu_damped = (n1..n6) and (dx, dy, dz) = R^T e_z; the plant
    (nu_damped = nu), the inner loop (nu_damped = nu_d) and the observer call it. Scalars,
    not arrays or tuples: so the plant's loop compiles as tight as with it written inline."""
    gx, gy, gz = arm[0, b], arm[1, b], arm[2, b]
    a1, a2, a3 = m[0, b] * u, m[1, b] * v, m[2, b] * w
    b1, b2, b3 = m[3, b] * p, m[4, b] * q, m[5, b] * r
    return (
        q * a3 - r * a2 + (dl[0, b] + dq[0, b] * abs(u)) * n1 - nw * dx,
        r * a1 - p * a3 + (dl[1, b] + dq[1, b] * abs(v)) * n2 - nw * dy,
        p * a2 - q * a1 + (dl[2, b] + dq[2, b] * abs(w)) * n3 - nw * dz,
        v * a3 - w * a2 + q * b3 - r * b2 + (dl[3, b] + dq[3, b] * abs(p)) * n4 + gz * dy - gy * dz,
        w * a1 - u * a3 + r * b1 - p * b3 + (dl[4, b] + dq[4, b] * abs(q)) * n5 + gx * dz - gz * dx,
        u * a2 - v * a1 + p * b2 - q * b1 + (dl[5, b] + dq[5, b] * abs(r)) * n6 + gy * dx - gx * dy,
    )

"""Vehicle model, eq. (9)-(10): structure, energy, integration accuracy, allocation."""

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.optimize import linprog

from sim.frames import quat_rate, quat_to_rot, rot_to_quat, rot_zyx
from sim.params import VehicleParams
from sim.plant_kernel import columns, rk4_kernel
from sim.plant_kernel import forces as compiled_forces
from sim.vehicle import (
    allocate,
    coriolis_matrix,
    damping_vector,
    derivative,
    kinetic_energy,
    model_forces,
    restoring,
    rk4_step,
)

VP = VehicleParams()
RNG = np.random.default_rng(42)


def random_nu(rng, scale=1.0):
    return rng.normal(scale=scale, size=6)


def test_coriolis_is_skew_and_does_no_work():
    for _ in range(100):
        nu = random_nu(RNG)
        C = coriolis_matrix(VP, nu)
        assert np.allclose(C, -C.T, atol=1e-12)
        assert abs(nu @ C @ nu) < 1e-12


def test_model_forces_match_the_matrix_form():
    """The one model of plant, inner loop and observer: C(nu) nu + D(nu) nu_d + g(eta); its
    compiled copy (plant_kernel.forces, what the loop runs) gives the same bits."""
    m, _, d_lin, d_quad, net, arm = VP.plant.columns
    for _ in range(100):
        nu, nu_d = random_nu(RNG), random_nu(RNG)
        R = rot_zyx(*RNG.uniform(-1, 1, 3))
        expected = (
            coriolis_matrix(VP, nu) @ nu
            + (VP.d_lin_array + VP.d_quad_array * np.abs(nu)) * nu_d
            + restoring(VP, R)
        )
        forces = model_forces(VP.plant, nu.tolist(), R[2].tolist(), nu_d.tolist())
        assert np.allclose(forces, expected, atol=1e-12)
        compiled = compiled_forces(m, d_lin, d_quad, net[0], arm, 0, *nu, *nu_d, *R[2])
        assert list(compiled) == forces


def test_scalar_plant_derivative_matches_matrix_route():
    """The float fast path of (10) against M^-1 (tau - C nu - D nu - g) with matrices."""
    M = np.diag(VP.m_diag)
    for _ in range(50):
        R = rot_zyx(*RNG.uniform(-1, 1, 3))
        nu = random_nu(RNG, 0.5)
        tau = RNG.normal(scale=20, size=6)
        current = RNG.normal(scale=0.2, size=3)
        x = np.concatenate((RNG.normal(size=3), rot_to_quat(R), nu))
        dx = np.array(derivative(VP.plant, x.tolist(), tau.tolist(), current.tolist()))
        forces = tau - coriolis_matrix(VP, nu) @ nu - damping_vector(VP, nu) - restoring(VP, R)
        assert np.allclose(dx[7:], np.linalg.solve(M, forces), atol=1e-10)
        assert np.allclose(dx[:3], R @ nu[:3] + current, atol=1e-12)  # (9a)
        assert np.allclose(dx[3:7], quat_rate(x[3:7], nu[3:]), atol=1e-12)  # (9b)


def test_a_buoyant_vehicle_at_rest_rises():
    """B - W = 2.3 N up: at rest and level, dw/dt = -(B - W) / (m + Z_wdot) (z is down)."""
    x = np.concatenate((np.zeros(3), [1.0, 0, 0, 0], np.zeros(6)))
    dx = derivative(VP.plant, x.tolist(), [0.0] * 6, [0.0] * 3)
    assert np.isclose(dx[9], -(VP.buoyancy - VP.weight) / VP.m_diag[2], rtol=1e-12)
    assert dx[9] < 0 and np.allclose(dx[7:9] + dx[10:], 0.0)


def test_restoring_rights_a_rolled_vehicle():
    """Buoyancy above gravity: a roll or pitch offset gives an acceleration back to level."""
    for angles, axis in (((0.3, 0, 0), 3), ((0, 0.3, 0), 4)):
        x = np.concatenate((np.zeros(3), rot_to_quat(rot_zyx(*angles)), np.zeros(6)))
        dx = derivative(VP.plant, x.tolist(), [0.0] * 6, [0.0] * 3)
        assert dx[7 + axis] < 0.0
    level = VehicleParams(r_b=(0.0, 0.0, 0.0), volume=VP.mass / VP.rho)
    assert np.allclose(restoring(level, rot_zyx(0.4, -0.2, 1.0)), 0.0, atol=1e-12)


def test_kinetic_energy_never_rises_without_forces():
    """tau = 0, no current, W = B at one point: dT/dt = -nu^T D nu <= 0 at every step."""
    neutral = VehicleParams(r_b=(0.0, 0.0, 0.0), volume=VP.mass / VP.rho)
    for _ in range(5):
        x = np.concatenate((np.zeros(3), rot_to_quat(rot_zyx(0.2, 0.1, 0.5)), random_nu(RNG)))
        energy = kinetic_energy(neutral, x[7:])
        for _ in range(2000):
            x = rk4_step(neutral.plant, x, np.zeros(6), np.zeros(3), 0.01)
            next_energy = kinetic_energy(neutral, x[7:])
            assert next_energy <= energy + 1e-12
            energy = next_energy
        assert energy < 0.05  # and it actually dissipates


def test_rk4_agrees_with_solve_ivp_over_a_manoeuvre():
    tau = np.array([20.0, -10.0, 15.0, 0.5, -0.3, 1.0])
    current = np.array([0.2, -0.1, 0.05])
    x0 = np.concatenate(([1.0, 2.0, 10.0], rot_to_quat(rot_zyx(0.1, -0.1, 0.3)), np.zeros(6)))

    def f(_t, x):
        return derivative(VP.plant, list(x), list(tau), list(current))

    ref = solve_ivp(f, (0.0, 10.0), x0, method="DOP853", rtol=1e-11, atol=1e-12)
    x = x0.copy()
    for _ in range(1000):
        x = rk4_step(VP.plant, x, tau, current, 0.01)
    assert np.linalg.norm(x[:3] - ref.y[:3, -1]) < 1e-5  # m, after 2.6 m of motion
    R_ref = quat_to_rot(ref.y[3:7, -1] / np.linalg.norm(ref.y[3:7, -1]))
    assert np.allclose(quat_to_rot(x[3:7]), R_ref, atol=1e-6)
    assert np.allclose(x[7:], ref.y[7:, -1], atol=1e-6)
    assert np.linalg.norm(x[:3] - x0[:3]) > 2.0


def python_rk4_step(pc, x, tau, current_n, dt):
    """Classical RK4 on `derivative` in Python floats, the quaternion renormalised: the
    reference of the compiled `rk4_step` (sim.plant_kernel)."""
    x0, t, c = x.tolist(), tau.tolist(), current_n.tolist()
    h = 0.5 * dt
    k1 = derivative(pc, x0, t, c)
    k2 = derivative(pc, [a + h * b for a, b in zip(x0, k1, strict=True)], t, c)
    k3 = derivative(pc, [a + h * b for a, b in zip(x0, k2, strict=True)], t, c)
    k4 = derivative(pc, [a + dt * b for a, b in zip(x0, k3, strict=True)], t, c)
    s = dt / 6.0
    ks = zip(x0, k1, k2, k3, k4, strict=True)
    x1 = [a + s * (b1 + 2.0 * (b2 + b3) + b4) for a, b1, b2, b3, b4 in ks]
    norm = math.sqrt(sum(q * q for q in x1[3:7]))
    x1[3:7] = (q / norm for q in x1[3:7])
    return np.array(x1)


def random_plant(rng):
    """The BlueROV2 with every coefficient scaled by up to 30 %, buoyancy off-centre."""
    scale = lambda v: tuple(float(a) for a in np.asarray(v) * rng.uniform(0.7, 1.3, np.size(v)))  # noqa: E731
    return VehicleParams(
        mass=VP.mass * rng.uniform(0.8, 1.2),
        inertia=scale(VP.inertia),
        added_mass=scale(VP.added_mass),
        d_lin=scale(VP.d_lin),
        d_quad=scale(VP.d_quad),
        r_b=tuple(rng.uniform(-0.02, 0.02, 3)),
    )


def random_state(rng):
    return np.concatenate(
        (rng.normal(size=3), rot_to_quat(rot_zyx(*rng.uniform(-1, 1, 3))), random_nu(rng, 0.5))
    )


def test_the_compiled_step_gives_the_bits_of_rk4_on_the_float_model():
    """Random plants, states, wrenches, currents and steps: the same bits. One batch of
    them at once gives each run's own (the columns of each plant are its own)."""
    plants, xs, taus, currents, dts = [], [], [], [], []
    for _ in range(100):
        vp = random_plant(RNG)
        x, tau, current = random_state(RNG), RNG.normal(scale=20, size=6), RNG.normal(0, 0.3, 3)
        dt = float(RNG.uniform(0.002, 0.05))
        expected = python_rk4_step(vp.plant, x, tau, current, dt)
        assert np.array_equal(rk4_step(vp.plant, x, tau, current, dt), expected)
        plants.append(vp.plant), xs.append(x), taus.append(tau), currents.append(current)
        dts.append(dt)
    batch = rk4_kernel(
        np.array(xs).T.copy(), np.array(taus).T.copy(), np.array(currents).T.copy(),
        np.array(dts), *columns(plants),
    )  # fmt: skip
    alone = [
        rk4_step(pc, x, t, c, dt)
        for pc, x, t, c, dt in zip(plants, xs, taus, currents, dts, strict=True)
    ]
    assert np.array_equal(batch.T, np.array(alone))


def test_rotation_stays_in_so3():
    x = np.concatenate((np.zeros(3), [1.0, 0, 0, 0], np.zeros(6)))
    tau = np.array([0, 0, 0, 0.5, 0.4, 0.8])
    for _ in range(20_000):
        x = rk4_step(VP.plant, x, tau, np.zeros(3), 0.01)
    R = quat_to_rot(x[3:7])
    assert np.allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
    assert np.linalg.norm(x[10:13]) > 0.1  # it did rotate


def test_allocation_is_full_rank_with_the_documented_axis_limits():
    B = VP.allocation
    assert np.linalg.matrix_rank(B) == 6
    limits = []
    for axis in range(6):
        res = linprog(
            -B[axis], A_eq=np.delete(B, axis, 0), b_eq=np.zeros(5), bounds=[(-24.9, 24.9)] * 8
        )
        limits.append(-res.fun)
    # MODEL.md: X 70 N, Y 69 N, Z 100 N, K 22, M 12, N 17 N m
    assert np.allclose(limits, [70.4, 68.7, 99.6, 21.9, 11.95, 17.0], atol=0.5)


def test_allocation_exact_below_limits_and_moments_first_above():
    tau = np.array([10.0, -5.0, 8.0, 0.5, 0.2, -0.4])
    f, applied, ratio = allocate(VP, tau)
    assert np.allclose(applied, tau, atol=1e-10) and ratio < 1.0
    for big in (10 * tau, np.array([200.0, 0, 0, 2.0, -1.0, 3.0])):
        f, applied, ratio = allocate(VP, big)
        assert ratio > 1.0
        assert f.max() <= VP.thruster_max_n + 1e-9 and f.min() >= VP.thruster_min_n - 1e-9
        assert np.allclose(applied[3:], big[3:], atol=1e-9)  # the moments are kept
        scale = applied[:3] @ big[:3] / (big[:3] @ big[:3])
        assert 0.0 < scale < 1.0 and np.allclose(applied[:3], scale * big[:3], atol=1e-9)
        assert np.isclose(f.max(), VP.thruster_max_n) or np.isclose(f.min(), VP.thruster_min_n)
    f, applied, ratio = allocate(VP, np.array([0, 0, 0, 100.0, 0, 0]))  # moments infeasible
    assert ratio > 1.0 and applied[3] > 20.0 and np.allclose(applied[[0, 1, 2, 4, 5]], 0, atol=1e-9)


def test_the_nominal_model_is_the_plant_off_by_exactly_the_model_error():
    """Each inertia, added-mass and damping coefficient and the net buoyancy scaled by
    1 +- model_error (both signs drawn), the rest untouched; the same seed, the same model."""
    from sim.config import preset, with_changes

    base = preset("paper").params
    nominal, plant = base.nominal, base.vehicle
    ratios = []
    for name in ("inertia", "added_mass", "d_lin", "d_quad"):
        a, b = np.asarray(getattr(nominal, name)), np.asarray(getattr(plant, name))
        nonzero = b != 0
        assert np.all(a[~nonzero] == 0)
        ratios += list(a[nonzero] / b[nonzero])
    ratios += [nominal.mass / plant.mass]
    ratios += [(nominal.buoyancy - nominal.weight) / (plant.buoyancy - plant.weight)]
    assert np.allclose(np.sort(np.abs(np.array(ratios) - 1.0)), base.model_error)
    assert {round(r, 9) for r in ratios} == {0.9, 1.1}  # both signs occur
    for name in ("rho", "gravity", "r_b", "thruster_max_n", "thruster_min_n"):
        assert getattr(nominal, name) == getattr(plant, name)
    assert with_changes(base, {"sensors.sigma_xyz": 1.0}).nominal == nominal  # seed only
    assert with_changes(base, {"seed": 1}).nominal != nominal
    assert with_changes(base, {"model_error": 0.0}).nominal == plant

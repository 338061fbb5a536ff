"""The closed loop: `step(state, command, params, rng) -> (state, outputs)`.

Each step runs fixed stages at time t = k dt: apply the command, sense (DVL every step, a
USBL ping when its timestamp is due, delivery when its acoustic delay has passed), estimate
(tracker at fix times, current observer every step), guide, control (outer loop (35)-(36),
attitude (34), inner loop (33), thrust allocation), integrate (RK4 plant, diver, current).
Outputs describe time t: the state before integration and the signals computed from it.

SimState fields: k (step index), t (s), x (13,) plant state (see sim.vehicle), diver,
current_n (true V_c), tracker, observer, guidance, n_pings (pings sent; the next is due at
(n_pings + 1) Ts), pending (USBL events in flight), last_event (the last delivered USBL
event), tau_applied (6,) the wrench of the last step, nu_d_prev (6,) and nu_d_dot (6,) its
low-passed rate, saturated_steps (steps whose thrust was cut), fault (a message once a
numerical fault stopped the loop).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from functools import cached_property

import numpy as np

from sim import commands as cmd
from sim.control import (
    PathReference,
    attitude_error,
    attitude_loop,
    inner_loop,
    outer_loop,
    path_lyapunov,
)
from sim.diver import DiverState, clamp_depth, step_diver
from sim.frames import euler_zyx, quat_to_rot, rot_to_quat, rot_z, rot_zyx
from sim.guidance import (
    GuidanceState,
    advance,
    heading_target,
    initial_guidance,
    path_reference,
    site_point,
    switch_position_mode,
)
from sim.observer import ObserverState, step_observer
from sim.ocean import initial_current, step_current
from sim.params import HeadingMode, PositionMode, SimParams
from sim.sensors import UsblEvent, dvl_velocity, ping
from sim.tracking import TrackerState, covariance_diag_at, estimate_at, initial_tracker, process_fix
from sim.vehicle import allocate, rk4_step

_ZERO6 = np.zeros(6)
_ZERO6.setflags(write=False)
_MAX_SPEED = 20.0  # m/s or rad/s: beyond this the integration has blown up


@dataclass(frozen=True)
class SimState:
    k: int
    t: float
    x: np.ndarray
    diver: DiverState
    current_n: np.ndarray
    tracker: TrackerState
    observer: ObserverState
    guidance: GuidanceState
    n_pings: int
    pending: tuple[UsblEvent, ...]
    last_event: UsblEvent | None
    tau_applied: np.ndarray
    nu_d_prev: np.ndarray
    nu_d_dot: np.ndarray
    saturated_steps: int = 0
    fault: str | None = None


@dataclass(frozen=True)
class Outputs:
    """Signals at time t, all in {N} unless the name says body. The fields are what the step
    computed anyway; the properties derive the rest only when read (a logger or a display
    reads a fraction of the steps)."""

    t: float
    x: np.ndarray  # (13,) plant state, see sim.vehicle
    R_nb: np.ndarray
    v_ground_b: np.ndarray  # body velocity over ground
    diver: DiverState  # the true diver
    tracker: TrackerState
    params: SimParams
    diver_p_hat: np.ndarray
    diver_v_hat: np.ndarray
    ref: PathReference
    guidance: GuidanceState  # modes, gamma, psi_ref at t
    e_p: np.ndarray  # (3,) body, eq. (13)
    R_e: np.ndarray  # attitude error, eq. (21)
    v_theta: float  # V_Theta, eq. (26)
    nu_d: np.ndarray  # (6,) velocity reference relative to the water
    tau: np.ndarray  # (6,) applied wrench
    thrust: np.ndarray  # (8,) thruster forces, N
    saturation: float  # allocation ratio; above 1 the command was scaled down
    current: np.ndarray  # true V_c
    current_hat: np.ndarray
    new_fix: np.ndarray | None  # a USBL fix delivered in this step, if any
    saturated_steps: int  # steps before t whose thrust command was cut

    @property
    def position_mode(self) -> PositionMode:
        return self.guidance.position_mode

    @property
    def heading_mode(self) -> HeadingMode:
        return self.guidance.heading_mode

    @property
    def gamma(self) -> float:
        return self.guidance.gamma

    @property
    def psi_ref(self) -> float:
        return self.guidance.psi_ref

    @cached_property
    def p_d_site(self) -> np.ndarray:
        """p_d(gamma_d), the path point closest to the site (or the R2 goal)."""
        return site_point(self.params.guidance, self.guidance, self.gamma_d, self.diver_p_hat)

    @cached_property
    def eta(self) -> np.ndarray:
        """(6,) x, y, z, phi, theta, psi."""
        return np.concatenate((self.x[:3], euler_zyx(self.R_nb)))

    @cached_property
    def nu(self) -> np.ndarray:
        """(6,) u, v, w over ground, p, q, r."""
        return np.concatenate((self.v_ground_b, self.x[10:13]))

    @property
    def q_nb(self) -> np.ndarray:
        return self.x[3:7]

    @property
    def diver_p(self) -> np.ndarray:
        return self.diver.p_n

    @property
    def diver_v(self) -> np.ndarray:
        return self.diver.v_n

    @cached_property
    def diver_var(self) -> np.ndarray:
        """(6,) diagonal of the estimate covariance at t."""
        return covariance_diag_at(self.params.filter, self.tracker, self.t)

    @property
    def p_d(self) -> np.ndarray:
        return self.ref.p_d_n

    @property
    def gamma_tilde(self) -> float:
        return self.ref.gamma_tilde

    @property
    def gamma_d(self) -> float:
        return self.gamma - self.ref.gamma_tilde

    @cached_property
    def v_p(self) -> float:
        """V_p, eq. (18)."""
        return path_lyapunov(self.params.gains, self.e_p, self.ref.gamma_tilde)

    @cached_property
    def attitude_error(self) -> float:
        """Angle of R_e, rad."""
        return math.acos(min(1.0, max(-1.0, (np.trace(self.R_e) - 1.0) / 2.0)))

    @cached_property
    def range(self) -> float:
        """AUV to the true diver, m."""
        return math.dist(self.x[:3], self.diver.p_n)

    @property
    def fix_age(self) -> float:
        """s since the last accepted fix."""
        return self.t - self.tracker.t_last_fix


def init_state(params: SimParams, rng: np.random.Generator) -> SimState:
    """The state at t = 0. The tracker starts at a first fix around the true diver position
    with zero velocity (paper Section VI)."""
    eta0, nu0 = np.array(params.initial.eta0, float), np.array(params.initial.nu0, float)
    R_nb = rot_zyx(*eta0[3:])
    current = initial_current(params.current)
    nu_r0 = nu0.copy()
    nu_r0[:3] -= R_nb.T @ current  # the vehicle starts with nu0 over ground
    x = np.concatenate((eta0[:3], rot_to_quat(R_nb), nu_r0))
    diver = DiverState.initial(params.diver)
    z0 = diver.p_n + params.sensors.sigma_xyz * rng.standard_normal(3)
    tracker = initial_tracker(params.filter, z0, 0.0)
    guidance = initial_guidance(params.guidance, eta0[:3], eta0[5], tracker.x[:3])
    observer = ObserverState(nu0[:3].copy(), np.zeros(3))  # the current is unknown
    zero = np.zeros(6)
    return SimState(0, 0.0, x, diver, current, tracker, observer, guidance, 0, (), None, zero,
                    zero, zero)  # fmt: skip


def apply_command(state: SimState, command: cmd.Command, params: SimParams) -> SimState:
    """Apply one typed command; called by `step` before its stages."""
    g = state.guidance
    if isinstance(command, cmd.DiverGesture):
        return apply_command(state, cmd.GESTURE_COMMANDS[command.gesture], params)
    if isinstance(command, cmd.SetHeadingMode):
        return replace(state, guidance=replace(g, heading_mode=command.mode))
    if isinstance(command, cmd.SetPositionMode):
        p_t_hat, v_t_hat = estimate_at(state.tracker, state.t)
        goal = None if command.goal_n is None else np.array(command.goal_n, float)
        g = switch_position_mode(
            params.guidance, g, command.mode, state.x[:3], params.site, p_t_hat, v_t_hat, goal
        )
        return replace(state, guidance=g)
    if isinstance(command, cmd.MoveDiver):
        p_n = np.array(command.p_n, float)
        p_n[2] = clamp_depth(params.diver, p_n[2])
        return replace(state, diver=replace(state.diver, p_n=p_n))
    if isinstance(command, cmd.SetDiverVelocity):
        diver = replace(state.diver, v_n=np.array(command.v_n, float), a_n=np.zeros(3))
        return replace(state, diver=diver)
    raise TypeError(f"unknown command {command!r}")


def step(
    state: SimState, command: cmd.Command | None, params: SimParams, rng: np.random.Generator
) -> tuple[SimState, Outputs]:
    """Advance the closed loop by one dt. After a numerical fault the state no longer moves
    (the outputs keep describing the last good state)."""
    if command is not None and state.fault is None:
        state = apply_command(state, command, params)
    s, t, dt = state, state.t, params.dt
    x = s.x
    R_nb = quat_to_rot(x[3:7])
    nu_r, omega = x[7:13], x[10:13]
    v_ground_b = nu_r[:3] + R_nb.T @ s.current_n

    # sense
    dvl = dvl_velocity(params.sensors, v_ground_b, rng)
    pending, n_pings = s.pending, s.n_pings
    if t >= (n_pings + 1) * params.sensors.period_s - 1e-9:  # the schedule never drifts
        pending += (ping(params.sensors, t, x[:3], R_nb, s.diver.p_n, rng),)
        n_pings += 1
    delivered = [e for e in pending if e.t_arrival <= t + 1e-9] if pending else ()
    if delivered:
        pending = tuple(e for e in pending if e.t_arrival > t + 1e-9)

    # estimate
    tracker = s.tracker
    new_fix = None
    for event in delivered:
        if event.t_meas >= tracker.t:  # a fix older than the estimate arrived too late
            tracker = process_fix(params.filter, tracker, event.t_meas, event.z_n)
            new_fix = event.z_n if event.z_n is not None else new_fix
    observer = step_observer(
        params.nominal, params.gains, s.observer, dvl, omega, R_nb, s.tau_applied, dt
    )
    p_t_hat, v_t_hat = estimate_at(tracker, t)

    # guide
    gp = params.guidance
    ref = path_reference(gp, s.guidance, params.site, p_t_hat, v_t_hat)
    v_ground_n = R_nb @ dvl
    psi_target = heading_target(gp, s.guidance, x[:3], ref.p_d_n, v_ground_n, p_t_hat, params.site)
    R_d = rot_z(s.guidance.psi_ref)  # roll and pitch references are zero

    # control
    v_d, e_p, gamma_dot = outer_loop(params.gains, ref, x[:3], R_nb, observer.current_hat_n)
    if s.guidance.position_mode is not PositionMode.FOLLOW:
        gamma_dot = 0.0
    R_e, v_theta = attitude_error(params.gains, R_nb, R_d)
    nu_d = np.concatenate((v_d, attitude_loop(params.gains, R_e)))
    nu_r_hat = np.concatenate((dvl - R_nb.T @ observer.current_hat_n, omega))
    nu_d_dot = _filtered_rate(params, s, nu_d)
    tau_cmd = inner_loop(params.nominal, params.gains, nu_d, nu_r_hat, R_nb, nu_d_dot)
    thrust, tau, ratio = allocate(params.vehicle, tau_cmd)

    # integrate
    x_next = rk4_step(params.vehicle.plant, x, tau, s.current_n, dt)
    guidance = advance(gp, s.guidance, psi_target, gamma_dot, ref, dt)
    next_state = SimState(
        s.k + 1,
        (s.k + 1) * dt,
        x_next,
        step_diver(params.diver, s.diver, t, dt, rng),
        step_current(params.current, s.current_n, dt, rng),
        tracker,
        observer,
        guidance,
        n_pings,
        pending,
        delivered[-1] if delivered else s.last_event,
        tau,
        nu_d,
        nu_d_dot,
        s.saturated_steps + (ratio > 1.0),
        _fault(x_next),
    )
    if next_state.fault is not None:
        next_state = replace(state, fault=next_state.fault)
    outputs = Outputs(
        t, x, R_nb, v_ground_b, s.diver, tracker, params, p_t_hat, v_t_hat, ref, s.guidance,
        e_p, R_e, v_theta, nu_d, tau, thrust, ratio, s.current_n, observer.current_hat_n,
        new_fix, s.saturated_steps,
    )  # fmt: skip
    return next_state, outputs


def _filtered_rate(params: SimParams, s: SimState, nu_d: np.ndarray) -> np.ndarray:
    """nu_d_dot for the M nu_d_dot term of (29), low-passed with accel_filter_s: nu_d jumps
    at each fix (the diver estimate does), and a raw finite difference would kick tau."""
    if not params.gains.use_accel_feedforward:
        return _ZERO6
    if s.k == 0:
        return np.zeros(6)
    raw = (nu_d - s.nu_d_prev) / params.dt
    return s.nu_d_dot + (params.dt / params.gains.accel_filter_s) * (raw - s.nu_d_dot)


def _fault(x: np.ndarray) -> str | None:
    values = x.tolist()
    if not math.isfinite(sum(values)):
        return "numerical fault: the vehicle state is not finite"
    if max(map(abs, values[7:13])) > _MAX_SPEED:
        return f"numerical fault: vehicle speed above {_MAX_SPEED:g} (integration unstable)"
    return None

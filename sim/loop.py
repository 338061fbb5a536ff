"""The closed loop: `step(state, command, params) -> (state, outputs)`, a chain of pure stages.

At time t = k dt a step applies the command, then runs
    sense      the vehicle's own navigation (position, attitude, rates), the DVL every step,
               a USBL ping when due and its delivery once the acoustic delay has passed;
    estimate   the diver tracker (eq. 1-8: predicted every T_s, updated at the fixes) and the
               current observer;
    guide      the path reference of the active mode (eq. 11-12, 15) and the heading target;
    control    outer loop (35)-(36), attitude (21)/(34), inner loop (33), thrust allocation;
    integrate  RK4 plant (9)-(10), diver, current, guidance state: the state at t + dt.
Each stage is a pure function of immutable inputs that returns an immutable record. The
state and the records are typed NamedTuples built by keyword (`_replace` for a change): they
are built every step, and a frozen dataclass costs three times as much to build. Only
`sense` reads the true diver, and the estimate, guidance and control stages see only what
it measured. Outputs describe time t: the state before integration and the signals computed
from it.

Random numbers come from one stream per source (`sim.streams`), addressed by step index or
ping number: the same seed gives the same diver, current, noise and model error whatever
the other settings, and a step needs no generator.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from sim import commands as cmd
from sim import streams
from sim.control import PathReference, path_lyapunov
from sim.control import kernels as control_kernels
from sim.diver import DiverState, clamp_depth, step_diver
from sim.frames import euler_zyx, quat_to_rot, rot_to_quat, rot_zyx
from sim.guidance import (
    HEADING_CODES,
    GuidanceState,
    advance,
    initial_guidance,
    reference_of,
    site_point,
    switch_position_mode,
)
from sim.guidance import kernels as guidance_kernels
from sim.localisation import measure, period
from sim.observer import ObserverState, step_observer
from sim.ocean import initial_current, step_current
from sim.params import DiverMotion, HeadingMode, Localisation, PositionMode, SimParams
from sim.sensors import FixEvent, dvl_velocity
from sim.streams import Source
from sim.tracking import (
    TrackerState,
    covariance_diag_at,
    estimate_at,
    initial_tracker,
    process_fix,
    sensor_noise,
    update,
)
from sim.vehicle import rk4_step

MAX_SPEED = 20.0  # m/s or rad/s: beyond this the integration has blown up
_EPS_T = 1e-9  # s, tolerance of time comparisons on the k dt grid


class SimState(NamedTuple):
    k: int  # step index
    t: float  # s, k dt
    x: np.ndarray  # (13,) plant state, see sim.vehicle
    diver: DiverState  # the true diver
    current_n: np.ndarray  # (3,) the true V_c
    tracker: TrackerState
    observer: ObserverState
    guidance: GuidanceState
    seed: int  # of the random streams
    n_pings: int  # pings sent; ping n reads draw n of the USBL stream (0: the initial fix)
    last_ping_t: float  # s, scheduled time of the last ping; the next is due a period later
    pending: tuple[FixEvent, ...]  # sensor events in flight
    last_event: FixEvent | None  # the last delivered sensor event
    tau_applied: np.ndarray  # (6,) the wrench of the last step (the observer's input)
    nu_d_prev: np.ndarray  # (6,) the last velocity reference
    nu_d_dot: np.ndarray  # (6,) its low-passed rate
    saturated_steps: int = 0  # steps whose thrust command was cut
    fault: str | None = None  # set once a numerical fault stopped the loop
    frozen_outputs: Outputs | None = None  # what the step that faulted reported


class Sensed(NamedTuple):
    """What the vehicle measures at t: its navigation (position, attitude and rates taken as
    known, as in the paper), the DVL, and the sensor events delivered in this step."""

    p_n: np.ndarray  # (3,) AUV position
    R_nb: np.ndarray  # attitude
    omega_b: np.ndarray  # (3,) body rates
    dvl_b: np.ndarray  # (3,) velocity over ground in {B}, measured
    delivered: tuple[FixEvent, ...]
    pending: tuple[FixEvent, ...]  # still in flight after this step
    n_pings: int
    last_ping_t: float


class Estimate(NamedTuple):
    tracker: TrackerState  # after the delivered fixes
    observer: ObserverState  # updated with the DVL at t and the last applied wrench
    p_t_hat: np.ndarray  # (3,) diver position estimate at t
    v_t_hat: np.ndarray  # (3,) diver velocity estimate
    new_fix: np.ndarray | None  # the last fix delivered in this step


class Guided(NamedTuple):
    ref: PathReference
    psi_target: float  # rad, the heading the R3 mode asks for (before slewing)


class Control(NamedTuple):
    e_p: np.ndarray  # (3,) body, eq. (13)
    gamma_dot: float  # rad/s, eq. (36); zero outside R1
    R_e: np.ndarray  # attitude error, eq. (21)
    v_theta: float  # V_Theta, eq. (26)
    nu_d: np.ndarray  # (6,) velocity reference relative to the water, (35) and (34)
    nu_d_dot: np.ndarray  # (6,) its low-passed rate
    thrust: np.ndarray  # (8,) thruster forces, N
    tau: np.ndarray  # (6,) applied wrench
    saturation: float  # allocation ratio; above 1 the command was cut


class Outputs(NamedTuple):
    """Signals at time t, all in {N} unless the name says body. The fields are what the step
    computed anyway; the properties derive the rest only when read (a logger or a display
    reads a fraction of the steps). A NamedTuple: built every step, it costs a quarter of
    a frozen dataclass."""

    t: float
    x: np.ndarray  # (13,) plant state, see sim.vehicle
    R_nb: np.ndarray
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
    last_event: FixEvent | None = None  # the last sensor event delivered by t

    @property
    def v_ground_b(self) -> np.ndarray:
        """Body velocity over ground, v_r + R^T V_c."""
        return self.x[7:10] + self.R_nb.T @ self.current

    @property
    def position_mode(self) -> PositionMode:
        return self.guidance.position_mode

    @property
    def target_heading(self) -> float:
        """psi_t, the heading of the target frame {T} (sim.guidance)."""
        return self.guidance.psi_t

    @property
    def heading_mode(self) -> HeadingMode:
        return self.guidance.heading_mode

    @property
    def gamma(self) -> float:
        return self.guidance.gamma

    @property
    def psi_ref(self) -> float:
        return self.guidance.psi_ref

    @property
    def p_d_site(self) -> np.ndarray:
        """p_d(gamma_d), the path point closest to the site (or the R2 goal)."""
        return site_point(self.params.guidance, self.guidance, self.gamma_d, self.diver_p_hat)

    @property
    def auv_p(self) -> np.ndarray:
        """(3,) AUV position in {N}: eta[:3], without eta's Euler angles."""
        return self.x[:3]

    @property
    def eta(self) -> np.ndarray:
        """(6,) x, y, z, phi, theta, psi."""
        return np.concatenate((self.x[:3], euler_zyx(self.R_nb)))

    @property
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

    @property
    def diver_var(self) -> np.ndarray:
        """(6,) diagonal of the estimate covariance at t."""
        return covariance_diag_at(self.params.tracking, self.tracker, self.t)

    @property
    def p_d(self) -> np.ndarray:
        return self.ref.p_d_n

    @property
    def gamma_tilde(self) -> float:
        return self.ref.gamma_tilde

    @property
    def gamma_d(self) -> float:
        return self.gamma - self.ref.gamma_tilde

    @property
    def v_p(self) -> float:
        """V_p, eq. (18)."""
        return path_lyapunov(self.params.gains, self.e_p, self.ref.gamma_tilde)

    @property
    def attitude_error(self) -> float:
        """Angle of R_e, rad."""
        (r00, _, _), (_, r11, _), (_, _, r22) = self.R_e.tolist()  # np.trace: 3x the time
        return math.acos(min(1.0, max(-1.0, (r00 + r11 + r22 - 1.0) / 2.0)))

    @property
    def range(self) -> float:
        """AUV to the true diver, m."""
        return math.dist(self.x[:3].tolist(), self.diver.p_n.tolist())  # 5x faster than arrays

    @property
    def poor_geometry(self) -> bool:
        """Range-only localisation whose horizontal estimate std exceeds
        range_only.poor_geometry_m: the AUV is not moving round the diver enough."""
        sp = self.params.sensors
        if sp.localisation is not Localisation.RANGE_ONLY:
            return False
        return math.sqrt(float(self.diver_var[:2].max())) > sp.range_only.poor_geometry_m

    @property
    def fix_age(self) -> float:
        """s since the last accepted fix."""
        return self.t - self.tracker.t_last_fix

    @property
    def reacquired_age(self) -> float:
        """s since the tracker last re-acquired the diver (inf: never)."""
        return self.t - self.tracker.t_reacquired


def init_state(params: SimParams) -> SimState:
    """The state at t = 0. The tracker starts at a first fix (USBL draw 0) around the true
    diver position with zero velocity (paper Section VI)."""
    eta0, nu0 = np.array(params.initial.eta0, float), np.array(params.initial.nu0, float)
    R_nb = rot_zyx(*eta0[3:])
    current = initial_current(params.current)
    nu_r0 = nu0.copy()
    nu_r0[:3] -= R_nb.T @ current  # the vehicle starts with nu0 over ground
    diver = DiverState.initial(params.diver)
    z0 = diver.p_n + params.sensors.sigma_xyz * streams.draw(params.seed, Source.USBL, 0)[:3]
    tracker = initial_tracker(params.tracking, z0, 0.0)
    zero = np.zeros(6)
    return SimState(
        k=0,
        t=0.0,
        x=np.concatenate((eta0[:3], rot_to_quat(R_nb), nu_r0)),
        diver=diver,
        current_n=current,
        tracker=tracker,
        observer=ObserverState(v_r_hat=nu0[:3].copy(), current_hat_n=np.zeros(3)),  # V_c unknown
        guidance=initial_guidance(params.guidance, eta0[:3], eta0[5], tracker.x[:3]),
        seed=params.seed,
        n_pings=0,
        last_ping_t=0.0,
        pending=(),
        last_event=None,
        tau_applied=zero,
        nu_d_prev=zero,
        nu_d_dot=zero,
    )


def apply_command(state: SimState, command: cmd.Command, params: SimParams) -> SimState:
    """Apply one typed command; called by `step` before its stages."""
    g = state.guidance
    if isinstance(command, cmd.DiverGesture):
        return apply_command(state, cmd.GESTURE_COMMANDS[command.gesture], params)
    if isinstance(command, cmd.SetHeadingMode):
        return state._replace(guidance=g._replace(heading_mode=command.mode))
    if isinstance(command, cmd.SetPositionMode):
        p_t_hat, v_t_hat = estimate_at(state.tracker, state.t)
        goal = None if command.goal_n is None else np.array(command.goal_n, float)
        g = switch_position_mode(
            params.guidance, g, command.mode, state.x[:3], params.site, p_t_hat, v_t_hat, goal
        )
        return state._replace(guidance=g)
    if isinstance(command, cmd.MoveDiver):
        p_n = np.array(command.p_n, float)
        p_n[2] = clamp_depth(params.diver, p_n[2])
        return state._replace(diver=state.diver._replace(p_n=p_n))
    if isinstance(command, cmd.SetDiverVelocity):
        diver = state.diver._replace(v_n=np.array(command.v_n, float), a_n=np.zeros(3))
        return state._replace(diver=diver)
    raise TypeError(f"unknown command {command!r}")


def step(
    state: SimState, command: cmd.Command | None, params: SimParams
) -> tuple[SimState, Outputs]:
    """Advance the closed loop by one dt. After a numerical fault the state no longer moves:
    the frozen state and the outputs of the step that faulted come back at once."""
    if state.fault is not None:
        return state, state.frozen_outputs
    if command is not None:
        state = apply_command(state, command, params)
    sensed = sense(state, params)
    est = estimate(state, params, sensed)
    guided = guide(state, params, sensed, est)
    ctrl = control(state, params, sensed, est, guided)
    outputs = _outputs(state, params, sensed, est, guided, ctrl)
    next_state = integrate(state, params, sensed, est, guided, ctrl)
    observer = next_state.observer
    fault = fault_of(next_state.x, observer.v_r_hat, observer.current_hat_n)
    if fault is not None:
        return state._replace(fault=fault, frozen_outputs=outputs), outputs
    return next_state, outputs


def sense(s: SimState, params: SimParams) -> Sensed:
    """Navigation, the DVL (v_g = v_r + R^T V_c plus noise) and the USBL at time t."""
    sp, t = params.sensors, s.t
    x = s.x
    R_nb = quat_to_rot(x[3:7])
    v_ground_b = x[7:10] + R_nb.T @ s.current_n
    dvl_noise = streams.draw(s.seed, Source.DVL, s.k) if sp.dvl_sigma > 0.0 else None
    pending, n_pings, last_ping_t = s.pending, s.n_pings, s.last_ping_t
    every = period(sp)
    due = last_ping_t + every  # a new period applies from the last ping on
    if t >= due - _EPS_T:
        n_pings += 1
        pending += (measure(sp, s.seed, n_pings, t, x[:3], R_nb, s.diver.p_n),)
        last_ping_t = due if due > t - every else t  # no drift, and no catch-up burst
    delivered = tuple(e for e in pending if e.t_arrival <= t + _EPS_T) if pending else ()
    if delivered:
        pending = tuple(e for e in pending if e.t_arrival > t + _EPS_T)
    return Sensed(
        p_n=x[:3],
        R_nb=R_nb,
        omega_b=x[10:13],
        dvl_b=dvl_velocity(sp, v_ground_b, dvl_noise),
        delivered=delivered,
        pending=pending,
        n_pings=n_pings,
        last_ping_t=last_ping_t,
    )


def estimate(s: SimState, params: SimParams, sensed: Sensed) -> Estimate:
    """The tracker processes the delivered fixes (eq. 5-6, in measurement order, with the
    predictions every T_s since the last one; a fix older than the estimate arrived too
    late and is dropped); the estimate is its prediction to t; the observer steps on the DVL."""
    tracker, new_fix, fp = s.tracker, None, params.tracking
    for event in sensed.delivered:
        if event.t_meas < tracker.t:
            continue
        if event.measurement is None:  # a USBL fix, or nothing measured: coast
            R = None
            if fp.match_sensor and event.z_n is not None:
                R = sensor_noise(params.sensors, event.z_n, sensed.p_n)
            tracker = process_fix(fp, tracker, event.t_meas, event.z_n, R)
        else:
            tracker = update(fp, tracker, event.t_meas, event.measurement)
        new_fix = event.z_n if event.z_n is not None else new_fix
    observer = step_observer(
        params.nominal,
        params.gains,
        s.observer,
        sensed.dvl_b,
        sensed.omega_b,
        sensed.R_nb,
        s.tau_applied,
        params.dt,
    )
    p_t_hat, v_t_hat = estimate_at(tracker, s.t)
    return Estimate(
        tracker=tracker, observer=observer, p_t_hat=p_t_hat, v_t_hat=v_t_hat, new_fix=new_fix
    )


def guide(s: SimState, params: SimParams, sensed: Sensed, est: Estimate) -> Guided:
    """The path reference of the position mode and the heading target of the R3 mode: one
    call of the compiled stage (`sim.guidance_kernel.guide_stage`)."""
    gs, kernel = s.guidance, guidance_kernels()
    out = np.empty(kernel.REFERENCE_SIZE)
    gamma_dot_d, gamma_tilde, w_t, psi_target = kernel.guide_stage(
        params.guidance.vector, gs.position_mode is PositionMode.FOLLOW,
        HEADING_CODES[gs.heading_mode], gs.gamma, gs.psi_t, gs.psi_ref, gs.goal_n,
        gs.offset_n, gs.offset_rate_n, params.site, est.p_t_hat, est.v_t_hat,
        sensed.p_n, sensed.R_nb, sensed.dvl_b, out,
    )  # fmt: skip
    return Guided(ref=reference_of(out, gamma_dot_d, gamma_tilde, w_t), psi_target=psi_target)


def control(
    s: SimState, params: SimParams, sensed: Sensed, est: Estimate, guided: Guided
) -> Control:
    """Outer loop (35)-(36), attitude loop (21)/(34) to R_d = R_z(psi_ref) (roll and pitch
    references zero), inner loop (33) on the DVL and the current estimate, allocation: one
    call of the compiled stage (`sim.control_kernel.control_stage`)."""
    ref, vp, kernel = guided.ref, params.vehicle, control_kernels()
    m, _, d_lin, d_quad, net, arm = params.nominal.plant.columns
    out = np.empty(kernel.OUT_SIZE)
    gamma_dot, v_theta, ratio = kernel.control_stage(
        params.gains.vector, m, d_lin, d_quad, net, arm, vp.allocation_pinv, vp.allocation,
        vp.thruster_max_n, vp.thruster_min_n, params.dt,
        sensed.p_n, sensed.R_nb, sensed.dvl_b, sensed.omega_b, est.observer.current_hat_n,
        ref.p_d_n, ref.v_ff_n, ref.dpd_dgamma_n, ref.gamma_dot_d, ref.gamma_tilde,
        s.guidance.position_mode is PositionMode.FOLLOW, s.guidance.psi_ref,
        s.nu_d_prev, s.nu_d_dot, s.k == 0, out,
    )  # fmt: skip
    return Control(
        e_p=out[kernel.E_P : kernel.R_E],
        gamma_dot=gamma_dot,
        R_e=out[kernel.R_E : kernel.NU_D].reshape(3, 3),
        v_theta=v_theta,
        nu_d=out[kernel.NU_D : kernel.NU_D_DOT],
        nu_d_dot=out[kernel.NU_D_DOT : kernel.THRUST],
        thrust=out[kernel.THRUST : kernel.TAU],
        tau=out[kernel.TAU :],
        saturation=ratio,
    )


def integrate(
    s: SimState, params: SimParams, sensed: Sensed, est: Estimate, guided: Guided, ctrl: Control
) -> SimState:
    """The state at t + dt: RK4 plant with tau and V_c held, diver, current, guidance."""
    dt, k = params.dt, s.k
    wander = params.diver.motion is DiverMotion.WANDER
    diver_noise = streams.draw(s.seed, Source.DIVER, k) if wander else None
    current_noise = streams.draw(s.seed, Source.CURRENT, k) if params.current.varying else None
    return SimState(
        k=k + 1,
        t=(k + 1) * dt,
        x=rk4_step(params.vehicle.plant, s.x, ctrl.tau, s.current_n, dt),
        diver=step_diver(params.diver, s.diver, s.t, dt, diver_noise),
        current_n=step_current(params.current, s.current_n, dt, current_noise),
        tracker=est.tracker,
        observer=est.observer,
        guidance=advance(
            params.guidance, s.guidance, guided.psi_target, ctrl.gamma_dot, guided.ref, dt
        ),
        seed=s.seed,
        n_pings=sensed.n_pings,
        last_ping_t=sensed.last_ping_t,
        pending=sensed.pending,
        last_event=sensed.delivered[-1] if sensed.delivered else s.last_event,
        tau_applied=ctrl.tau,
        nu_d_prev=ctrl.nu_d,
        nu_d_dot=ctrl.nu_d_dot,
        saturated_steps=s.saturated_steps + (ctrl.saturation > 1.0),
    )


def _outputs(
    s: SimState, params: SimParams, sensed: Sensed, est: Estimate, guided: Guided, ctrl: Control
) -> Outputs:
    return Outputs(
        t=s.t,
        x=s.x,
        R_nb=sensed.R_nb,
        diver=s.diver,
        tracker=est.tracker,
        params=params,
        diver_p_hat=est.p_t_hat,
        diver_v_hat=est.v_t_hat,
        ref=guided.ref,
        guidance=s.guidance,
        e_p=ctrl.e_p,
        R_e=ctrl.R_e,
        v_theta=ctrl.v_theta,
        nu_d=ctrl.nu_d,
        tau=ctrl.tau,
        thrust=ctrl.thrust,
        saturation=ctrl.saturation,
        current=s.current_n,
        current_hat=est.observer.current_hat_n,
        new_fix=est.new_fix,
        saturated_steps=s.saturated_steps,
        last_event=sensed.delivered[-1] if sensed.delivered else s.last_event,
    )


def load_kernels() -> None:
    """Compile the step's kernels (sim.plant_kernel, sim.control_kernel), or load them from
    numba's cache, now: a server does this before it serves, not in a tab's first step."""
    params = SimParams()
    step(init_state(params), None, params)


def fault_of(x: np.ndarray, v_r_hat: np.ndarray, current_hat_n: np.ndarray) -> str | None:
    """The numerical fault of a step's end state, if any. The observer's estimates are
    checked too: a diverging observer grows far faster than the vehicle, and caught near
    MAX_SPEED it faults at the same step in every engine, not at whichever step its values
    happen to overflow."""
    values = x.tolist()
    if not math.isfinite(sum(values)):
        return "numerical fault: the vehicle state is not finite"
    if max(map(abs, values[7:13])) > MAX_SPEED:
        return f"numerical fault: vehicle speed above {MAX_SPEED:g} (integration unstable)"
    if not max(map(abs, v_r_hat.tolist() + current_hat_n.tolist())) <= MAX_SPEED:  # or NaN
        return (
            f"numerical fault: the current observer diverged (estimate above {MAX_SPEED:g} m/s;"
            " lower observer_l1 or observer_l2)"
        )
    return None

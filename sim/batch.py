"""Batch engine: B closed-loop runs at once, each giving what `sim.runner.run` gives alone.

`run_batch(params_list)` runs the stages of `sim.loop.step` (sense, estimate, guide,
control, integrate) for all runs together along a numpy batch axis: every per-run quantity
is an array whose LAST axis is the run, a (3, B) position, a (6, 6, B) covariance, a (B,)
gain. Any field of SimParams may differ between runs (gains, vehicle, sensors, filter, diver
motion, current, dt, duration, log_every, modes, path shape, target frame, anchor): the
categorical choices (position and heading mode, path shape and anchor, diver motion, USBL
model, an R matched to it, varying current, DVL noise, acceleration feed-forward) are
masks, and each variant is computed only when a run in the batch uses it. A run that
locates the diver by other means than the USBL (LBL, range-only, visual), or with another
tracker than the CV filter (`scalar_only`), is run by the scalar loop
(sim.runner) instead, so a mixed batch still gives every run's own numbers, the others at
batch speed. The plant's RK4 step, the bulk of the work, is the numba kernel the scalar loop
steps too (`sim.plant_kernel`, a loop over the runs; compiled once and cached, see
bench/bench_batch.py --cold); the rest is numpy.

Equivalence with the scalar loop: each stage is written element-wise in the scalar code's
order of operations; the matrix products (BLAS here, written out in the scalar loop's
compiled stages) and numpy's atan2/asin/acos differ by an ulp, and these differences
circulate in the closed loop at about 1e-13 relative over 200 s. The
decisions (ping due, fix gate, thrust cut, speed limit, depth bound, fault) are the scalar
code's comparisons on those values. Random numbers are read from sim.streams by (seed,
source, index) as the scalar loop reads them, a block (streams.BLOCK draws) at a time per
run; sources a run does not use are never drawn.

Runs advance in lock step k = 0, 1, ..., each with its own dt (t = k dt). A run leaves the
batch when it reaches its n_steps or faults (sim.loop.fault_of, the runner's error text);
the arrays are then compacted to the runs still going, so a short run costs nothing after
it ends and a faulted run poisons no other.
"""

from __future__ import annotations

import collections
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from sim import streams
from sim.guidance import MIN_BEARING_DISTANCE, MIN_COURSE_SPEED, TRANSITION_SPEED, path_axes
from sim.log import COLUMNS, HEADING_MODES, POSITION_MODES, Log
from sim.loop import MAX_SPEED, fault_of, init_state
from sim.metrics import metrics
from sim.params import (
    DiverMotion,
    Localisation,
    PathAnchor,
    PositionMode,
    SimParams,
    TargetFrame,
    TrackerKind,
    UsblModel,
)
from sim.plant_kernel import columns, rk4_kernel
from sim.runner import SimulationError, run
from sim.sensors import LOSS_A, LOSS_B, LOSS_C, LOSS_D
from sim.streams import Source
from sim.tracking import ANY_GATED_FACTOR, MIN_VARIANCE, SAMPLE_TOLERANCE, noise_of_steps

_BLOCK = streams.BLOCK
_P1 = np.array([1, 2, 0])  # cyclic permutations for the cross products
_P2 = np.array([2, 0, 1])
_YXX, _ZZY, _XXY, _YZZ, _ZYX = (np.array(i) for i in ([1, 0, 0], [2, 2, 1], [0, 0, 1], [1, 2, 2],
                                                       [2, 1, 0]))  # fmt: skip
_DIAG, _PLUS, _MINUS = np.array([0, 4, 8]), np.array([3, 2, 7]), np.array([1, 6, 5])
_I3, _J3 = np.arange(3), np.arange(3, 6)
_FOLLOW = POSITION_MODES.index(PositionMode.FOLLOW)
_HEADING = {m.value: HEADING_MODES.index(m) for m in HEADING_MODES}
_MOTION = {DiverMotion.CONSTANT: 0, DiverMotion.WANDER: 1, DiverMotion.SCRIPTED: 2}


@dataclass(frozen=True)
class BatchRun:
    """One run of a batch: its log (None if it faulted) or the runner's error text, and the
    tracker's fix counts at the end (before the faulting step for a faulted run).

    The logs of one batch are views into one array (runs x rows x columns): keeping one log
    keeps that array; copy `log.data` to keep a few runs of a large batch."""

    log: Log | None
    error: str | None
    n_accepted: int = 0
    n_rejected: int = 0
    n_missed: int = 0


Hook = Callable[[float], None] | None
HOOK_EVERY = 50  # steps between two progress calls at most (and 1 % of the steps at least)


def run_batch(params_list: Sequence[SimParams], progress: Hook = None) -> list[BatchRun]:
    """Run every scenario for its duration; run i gives what `sim.runner.run(params_list[i])`
    gives (its Log, or its SimulationError text).

    `progress(fraction)`: called with the fraction of the batch's steps done (of its longest
    run) every 1 % of them or HOOK_EVERY steps, whichever is fewer, and with 1.0 at the end.
    An exception it raises (e.g. to cancel) abandons the batch and propagates."""
    return _simulate(list(params_list), COLUMNS, progress)


def batch_metrics(
    params_list: Sequence[SimParams], progress: Hook = None
) -> list[dict[str, float] | str]:
    """sim.metrics.metrics of each run's log, or the error text of a run that faulted;
    `progress` as in `run_batch`.

    Only the columns the metrics read (_METRIC_COLUMNS) are kept while the batch runs, a
    third of the memory of full logs; reading another one raises KeyError."""
    params_list = list(params_list)
    runs = _simulate(params_list, _METRIC_COLUMNS, progress)
    return [run.error if run.log is None else metrics(run.log, p)
            for run, p in zip(runs, params_list, strict=True)]  # fmt: skip


_METRIC_COLUMNS = (
    "t", "x", "y", "phi", "theta", "psi", "range", "saturated_steps",
    *(f"{w}_{a}" for w in ("diver", "diver_hat", "current", "current_hat") for a in "xyz"),
    *(f"{w}_v{a}" for w in ("diver", "diver_hat") for a in "xyz"),
)  # fmt: skip


class _Batch:
    """Named arrays with the run on the last axis (except those named in `shared`); `take`
    keeps some runs."""

    shared: tuple[str, ...] = ()

    def take(self, idx: np.ndarray):
        new = object.__new__(type(self))
        for name, value in vars(self).items():
            if isinstance(value, _Batch):
                value = value.take(idx)
            elif isinstance(value, np.ndarray) and name not in self.shared:
                value = value[..., idx]
            setattr(new, name, value)
        new.refresh()
        return new

    def refresh(self) -> None:
        pass


def _rows(values) -> np.ndarray:
    """(n, B) from B per-run sequences of n numbers."""
    return np.array(values, dtype=float).T.copy()


class _Consts(_Batch):
    """Per-run parameters, precomputed exactly as the scalar code computes them."""

    shared = ("alloc", "alloc_pinv")

    def __init__(self, ps: list[SimParams]):
        f = np.array
        self.run = np.arange(len(ps))
        self.seed = f([p.seed for p in ps])
        self.dt = f([p.dt for p in ps], float)
        self.n_steps = f([round(p.duration / p.dt) for p in ps])
        self.log_every = f([p.log_every for p in ps])
        self._plant(ps)
        self._gains(ps)
        self._guidance(ps)
        self._sensors(ps)
        self._diver(ps)
        self._current(ps)
        self.refresh()

    def _plant(self, ps):
        self.plant = _Model([p.vehicle.plant for p in ps])
        self.nominal = _Model([p.nominal.plant for p in ps])
        self.f_max = np.array([p.vehicle.thruster_max_n for p in ps], float)
        self.f_min = np.array([p.vehicle.thruster_min_n for p in ps], float)
        self.alloc = ps[0].vehicle.allocation  # the thruster layout is not a parameter
        self.alloc_pinv = ps[0].vehicle.allocation_pinv

    def _gains(self, ps):
        g = [p.gains for p in ps]
        self.kd_m = _rows([gi.kd_bandwidth * p.nominal.m_diag for gi, p in zip(g, ps, strict=True)])
        self.k_p = np.array([gi.k_p for gi in g])
        self.kl2 = np.array([(gi.k_p / gi.lambda_p) ** 2 for gi in g])
        self.k_gamma = np.array([gi.k_gamma for gi in g])
        self.rho_gamma = np.array([gi.rho_gamma for gi in g])
        self.k_gt = np.array([gi.k_gamma_tilde for gi in g])
        self.qqt = _rows([gi.qqt for gi in g])
        self.k_omega = np.array([gi.k_omega for gi in g])
        self.l1 = np.array([gi.observer_l1 * p.dt for gi, p in zip(g, ps, strict=True)])
        self.l2 = np.array([gi.observer_l2 * p.dt for gi, p in zip(g, ps, strict=True)])
        self.limits = _rows([gi.speed_limits for gi in g])
        self.use_ff = np.array([gi.use_accel_feedforward for gi in g])
        self.ff_gain = np.array([p.dt / gi.accel_filter_s for gi, p in zip(g, ps, strict=True)])

    def _guidance(self, ps):
        gp = [p.guidance for p in ps]
        self.axis_a, self.axis_b = _rows([path_axes(g) for g in gp])
        self.diver_frame = np.array([g.target_frame is TargetFrame.DIVER for g in gp])
        self.frame_time = np.array([g.frame_time_s for g in gp])
        self.frame_rate_max = np.array([g.frame_rate_max for g in gp])
        self.frame_min_speed = np.array([g.frame_min_speed for g in gp])
        self.fixed_anchor = np.array([g.path_anchor is PathAnchor.FIXED for g in gp])
        self.anchor = np.array([math.radians(g.anchor_deg) for g in gp])
        self.orbit = np.array([g.path_anchor is PathAnchor.ORBIT for g in gp])
        self.orbit_rate = np.array([g.orbit_rate for g in gp])
        self.site = _rows([p.site for p in ps])
        self.near = np.array([g.near_distance for g in gp])
        self.r_reg2 = np.array([g.site_rate_radius * g.site_rate_radius for g in gp])
        self.max_turn = np.array([g.heading_rate_max * p.dt for g, p in zip(gp, ps, strict=True)])
        self.blend_w = np.array([1.0 / g.blend_time for g in gp])

    def _sensors(self, ps):
        sp = [p.sensors for p in ps]
        self.period = np.array([s.period_s for s in sp])
        self.sigma_xyz = np.array([s.sigma_xyz for s in sp])
        self.realistic = np.array([s.usbl_model is UsblModel.REALISTIC for s in sp])
        self.sound = np.array([s.sound_speed for s in sp])
        self.blind_el = np.array([math.radians(90.0 - s.blind_cone_deg) for s in sp])
        self.keep = np.array([1.0 - s.dropout_prob for s in sp])
        self.max_range = np.array([s.max_range_m for s in sp])
        self.sigma_angle = np.array([math.radians(s.sigma_angle_deg) for s in sp])
        self.inflation = np.array([s.horizontal_inflation - 1.0 for s in sp])
        self.sigma_r = np.array([s.sigma_range_m for s in sp])
        self.sigma_rf = np.array([s.sigma_range_frac for s in sp])
        self.dvl_sigma = np.array([s.dvl_sigma for s in sp])
        fp = [p.filter for p in ps]
        self.q = np.array([f.sigma_q**2 for f in fp])
        self.r_diag = _rows([f.r_diag for f in fp])
        self.match_sensor = np.array([f.match_sensor for f in fp], bool)
        self.gate = np.array([f.gate_chi2 for f in fp])
        self.ts = np.array([p.tracking.sample_period for p in ps])  # inf: one prediction per fix
        self.reacquire = np.array([f.reacquire_fixes for f in fp])
        self.p0 = _rows([(f.p0_pos,) * 3 + (f.p0_vel,) * 3 for f in fp])

    def _diver(self, ps):
        dp = [p.diver for p in ps]
        self.motion = np.array([_MOTION[d.motion] for d in dp])
        self.depth_min = np.array([d.depth_min for d in dp], float)
        self.depth_max = np.array([d.depth_max for d in dp], float)
        decay = [math.exp(-p.dt / d.wander_tau_s) for d, p in zip(dp, ps, strict=True)]
        self.decay = np.array(decay)
        self.wander_noise = np.array([d.wander_accel * math.sqrt(1.0 - a * a)
                                      for d, a in zip(dp, decay, strict=True)])  # fmt: skip
        self.speed_max = np.array([d.speed_max for d in dp], float)
        n_legs = max([len(d.legs) for d in dp] + [1])
        self.n_legs = np.array([len(d.legs) for d in dp])
        self.leg_end = np.full((n_legs, len(ps)), np.inf)
        self.leg_v = np.zeros((3, n_legs, len(ps)))
        for j, d in enumerate(dp):
            elapsed = 0.0
            for i, (duration, v_n) in enumerate(d.legs):
                elapsed += duration
                self.leg_end[i, j] = elapsed
                self.leg_v[:, i, j] = v_n

    def _current(self, ps):
        cp = [p.current for p in ps]
        self.varying = np.array([c.varying for c in cp])
        self.c_mean = _rows([c.v_n for c in cp])
        a = [math.exp(-p.dt / c.tau_s) for c, p in zip(cp, ps, strict=True)]
        self.c_decay = np.array(a)
        self.c_noise = np.array(
            [c.sigma * math.sqrt(1.0 - ai * ai) for c, ai in zip(cp, a, strict=True)]
        )

    def refresh(self) -> None:
        """Which variants some run of the batch needs."""
        self.n = len(self.run)
        self.min_steps = int(self.n_steps.min()) if self.n else 0
        self.log_every_varies = bool(np.any(self.log_every != self.log_every[:1]))
        self.any_realistic = bool(self.realistic.any())
        self.dvl_noisy = self.dvl_sigma > 0.0
        self.any_dvl = bool(self.dvl_noisy.any())
        self.any_ff = bool(self.use_ff.any())
        self.wander = self.motion == _MOTION[DiverMotion.WANDER]
        self.scripted = (self.motion == _MOTION[DiverMotion.SCRIPTED]) & (self.n_legs > 0)
        self.any_wander = bool(self.wander.any())
        self.any_scripted = bool(self.scripted.any())
        self.any_varying = bool(self.varying.any())
        self.any_diver_frame = bool(self.diver_frame.any())
        self.any_fixed_anchor = bool(self.fixed_anchor.any())
        self.any_orbit = bool(self.orbit.any())


class _State(_Batch):
    """The closed-loop state of sim.loop.SimState, batched; plus the draw buffers."""

    def __init__(self, ps: list[SimParams], c: _Consts):
        states = [init_state(p) for p in ps]
        col = lambda get: np.array([get(s) for s in states], dtype=float).T.copy()  # noqa: E731
        icol = lambda get: np.array([get(s) for s in states], dtype=np.int64)  # noqa: E731
        self.x = col(lambda s: s.x)
        self.diver_p = col(lambda s: s.diver.p_n)
        self.diver_v = col(lambda s: s.diver.v_n)
        self.diver_a = col(lambda s: s.diver.a_n)
        self.current = col(lambda s: s.current_n)
        self.tr_x = col(lambda s: s.tracker.x)
        self.tr_P = np.stack([s.tracker.P for s in states], axis=-1)
        self.tr_t = col(lambda s: s.tracker.t)
        self.tr_fix_t = col(lambda s: s.tracker.t_last_fix)
        self.n_accepted = icol(lambda s: s.tracker.n_accepted)
        self.n_rejected = icol(lambda s: s.tracker.n_rejected)
        self.n_missed = icol(lambda s: s.tracker.n_missed)
        if any(s.tracker.gated for s in states):
            raise ValueError("init_state with gated fixes is not supported")
        self.g_z = np.zeros((3, 2, c.n))  # sim.tracking's gated fixes, the newest in slot 1
        self.g_t = np.zeros((2, c.n))
        self.g_len = np.zeros(c.n, np.int64)
        self.g_run = np.zeros(c.n, np.int64)
        self.g_streak = np.zeros(c.n, np.int64)
        self.n_reacquired = icol(lambda s: s.tracker.n_reacquired)
        self.v_r_hat = col(lambda s: s.observer.v_r_hat)
        self.c_hat = col(lambda s: s.observer.current_hat_n)
        self.pos_mode = icol(lambda s: POSITION_MODES.index(s.guidance.position_mode))
        self.head_mode = icol(lambda s: HEADING_MODES.index(s.guidance.heading_mode))
        self.gamma = col(lambda s: s.guidance.gamma)
        self.goal = col(lambda s: s.guidance.goal_n)
        self.offset = col(lambda s: s.guidance.offset_n)
        self.offset_rate = col(lambda s: s.guidance.offset_rate_n)
        self.psi_ref = col(lambda s: s.guidance.psi_ref)
        self.psi_t = col(lambda s: s.guidance.psi_t)
        self.n_pings = icol(lambda s: s.n_pings)
        self.last_ping_t = col(lambda s: s.last_ping_t)
        self.tau = col(lambda s: s.tau_applied)
        self.nu_d_prev = col(lambda s: s.nu_d_prev)
        self.nu_d_dot = col(lambda s: s.nu_d_dot)
        self.saturated = icol(lambda s: s.saturated_steps)
        if any(s.pending for s in states):
            raise ValueError("init_state with USBL events in flight is not supported")
        self._queue(4, c.n)
        self._draw_buffers(c)
        self.refresh()

    def _queue(self, capacity: int, n: int) -> None:
        """USBL events in flight: slot j of run b holds ping q_n[j, b] if q_used[j, b]."""
        self.q_used = np.zeros((capacity, n), bool)
        self.q_n = np.zeros((capacity, n), np.int64)
        self.q_t_meas = np.zeros((capacity, n))
        self.q_t_arrival = np.zeros((capacity, n))
        self.q_z = np.zeros((3, capacity, n))
        self.q_lost = np.zeros((capacity, n), bool)

    def grow_queue(self) -> None:
        old = {k: getattr(self, k) for k in ("q_used", "q_n", "q_t_meas", "q_t_arrival",
                                              "q_z", "q_lost")}  # fmt: skip
        capacity = self.q_used.shape[0]
        self._queue(2 * capacity, self.q_used.shape[1])
        for name, value in old.items():
            getattr(self, name)[..., :capacity, :] = value

    def _draw_buffers(self, c: _Consts) -> None:
        """One block of draws per run and source (zeros for runs that do not use it)."""
        self.usbl_block = np.full(c.n, -1)
        self.usbl_draws = np.zeros((4, _BLOCK, c.n))
        used = {Source.DIVER: c.any_wander, Source.CURRENT: c.any_varying, Source.DVL: c.any_dvl}
        self.step_draws = {s: np.zeros((3, _BLOCK, c.n)) for s, u in used.items() if u}

    def take(self, idx):
        new = super().take(idx)
        new.step_draws = {s: d[..., idx] for s, d in self.step_draws.items()}
        return new

    def refresh(self) -> None:
        self.any_offset = bool(np.any(self.offset) or np.any(self.offset_rate))
        self.follow = self.pos_mode == _FOLLOW
        self.all_follow = bool(self.follow.all())


# --- random numbers ------------------------------------------------------------------------


def _refill_step_draws(c: _Consts, s: _State, k: int) -> None:
    """At each block boundary of the step index, the block of every run that uses a source."""
    users = {Source.DIVER: c.wander, Source.CURRENT: c.varying, Source.DVL: c.dvl_noisy}
    for source, buf in s.step_draws.items():
        for j in np.flatnonzero(users[source]):
            buf[:, :, j] = streams.block(int(c.seed[j]), source, k // _BLOCK).T


def _usbl_draws(c: _Consts, s: _State, runs: np.ndarray, n: np.ndarray) -> np.ndarray:
    """(4, len(runs)) draws number n of the USBL stream of each run."""
    blocks = n // _BLOCK
    for j, b in zip(
        runs[s.usbl_block[runs] != blocks], blocks[s.usbl_block[runs] != blocks], strict=True
    ):
        s.usbl_draws[:, :, j] = streams.block(int(c.seed[j]), Source.USBL, int(b)).T
        s.usbl_block[j] = b
    return s.usbl_draws[:, n % _BLOCK, runs]


# --- small algebra on (3, B) arrays ----------------------------------------------------------


def _wrap(a):
    """sim.frames.wrap_angle: to [-pi, pi)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def _quat_to_rot(q: np.ndarray) -> np.ndarray:
    """(3, 3, B) R_nb of unit quaternions (4, B), the formulas of sim.frames.quat_to_rot."""
    w, v = q[0], q[1:4]
    sq = v * v
    diag = 1 - 2 * (sq[_YXX] + sq[_ZZY])  # r00, r11, r22
    cross = v[_XXY] * v[_YZZ]  # xy, xz, yz
    wv = w * v[_ZYX]  # wz, wy, wx
    plus, minus = 2 * (cross + wv), 2 * (cross - wv)
    R = np.empty((9, q.shape[1]))
    R[_DIAG] = diag
    R[_PLUS] = plus  # r10, r02, r21
    R[_MINUS] = minus  # r01, r20, r12
    return R.reshape(3, 3, -1)


def _stack(*rows: np.ndarray) -> np.ndarray:
    """np.stack of equal-shaped rows, without its overhead."""
    out = np.empty((len(rows), *rows[0].shape))
    for i, row in enumerate(rows):
        out[i] = row
    return out


def _rt(R: np.ndarray, a: np.ndarray) -> np.ndarray:
    """R^T a."""
    return R[0] * a[0] + R[1] * a[1] + R[2] * a[2]


def _r(R: np.ndarray, a: np.ndarray) -> np.ndarray:
    """R a."""
    return R[:, 0] * a[0] + R[:, 1] * a[1] + R[:, 2] * a[2]


def _dot3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


class _Model(_Batch):
    """sim.params.PlantCoefficients of each run, as (n, B) rows."""

    def __init__(self, pcs):
        self.m, self.m_inv, self.d_lin, self.d_quad, self.net, self.arm = columns(pcs)
        self.arm_1, self.arm_2 = self.arm[_P1], self.arm[_P2]  # for the cross product of g(eta)


def _model_forces(md: _Model, nu: np.ndarray, down: np.ndarray, nu_damped: np.ndarray):
    """sim.vehicle.model_forces: C(nu) nu + D(nu) nu_damped + g(eta), (6, B), with down the
    {N} down axis seen in {B} (the last row of R_nb)."""
    f = _coriolis(md.m, nu) + (md.d_lin + md.d_quad * np.abs(nu)) * nu_damped
    f[:3] -= md.net * down
    f[3:] += md.arm_2 * down[_P1]
    f[3:] -= md.arm_1 * down[_P2]
    return f


_C_X1, _C_Y1 = np.array([4, 5, 3, 1, 2, 0]), np.array([2, 0, 1, 2, 0, 1])  # q a3, r a1, ...
_C_X2, _C_Y2 = np.array([5, 3, 4, 2, 0, 1]), np.array([1, 2, 0, 1, 2, 0])  # r a2, p a3, ...
_C_B1, _C_B2 = np.array([5, 3, 4]), np.array([4, 5, 3])  # b3 b1 b2, b2 b3 b1


def _coriolis(m: np.ndarray, nu: np.ndarray) -> np.ndarray:
    """C(nu_r) nu_r = [w x (M_v v); v x (M_v v) + w x (M_w w)] (sim.vehicle.model_forces):
    with a = M nu, rows q a3 - r a2, ... and v a3 - w a2 + q b3 - r b2, ..."""
    ab = m * nu
    x1, x2 = nu[_C_X1], nu[_C_X2]
    c = x1 * ab[_C_Y1] - x2 * ab[_C_Y2]
    c[3:] = c[3:] + x1[:3] * ab[_C_B1] - x2[:3] * ab[_C_B2]
    return c


# --- plant, eq. (9)-(10), and its RK4 step ---------------------------------------------------


def _rk4(c: _Consts, x, tau, current) -> np.ndarray:
    """sim.vehicle.rk4_step of every run: tau and V_c held, the quaternion renormalised."""
    p = c.plant
    return rk4_kernel(x, tau, current, c.dt, p.m, p.m_inv, p.d_lin, p.d_quad, p.net, p.arm)


# --- sense: DVL, USBL pings and their delivery ----------------------------------------------


def _dvl(c: _Consts, s: _State, k: int, v_ground_b: np.ndarray) -> np.ndarray:
    """sim.sensors.dvl_velocity with draw k of the DVL stream."""
    if not c.any_dvl:
        return v_ground_b
    noisy = v_ground_b + c.dvl_sigma * s.step_draws[Source.DVL][:, k % _BLOCK]
    return np.where(c.dvl_noisy, noisy, v_ground_b)


def _ping(c: _Consts, s: _State, t: np.ndarray, x: np.ndarray, R: np.ndarray) -> None:
    """Send the pings that are due (the schedule of sim.loop) into the queue of events."""
    due = s.last_ping_t + c.period
    runs = np.flatnonzero(t >= due - 1e-9)
    if not runs.size:
        return
    n = s.n_pings[runs] + 1
    d = _usbl_draws(c, s, runs, n)
    t_r = t[runs]
    z = s.diver_p[:, runs] + c.sigma_xyz[runs] * d[:3]  # PAPER
    t_arrival, lost = t_r, np.zeros(runs.size, bool)
    if c.any_realistic:
        z_r, t_arr_r, lost_r = _realistic_ping(c, runs, t_r, x, R, s.diver_p, d)
        real = c.realistic[runs]
        z = np.where(real, z_r, z)
        t_arrival, lost = np.where(real, t_arr_r, t_arrival), real & lost_r
    _enqueue(s, runs, n, t_r, t_arrival, z, lost)
    s.n_pings[runs] = n
    period = c.period[runs]
    s.last_ping_t[runs] = np.where(due[runs] > t_r - period, due[runs], t_r)


def _realistic_ping(c, runs, t, x, R, diver_p, d):
    """sim.sensors._realistic_ping for the runs that ping: (z (3, n), t_arrival, lost)."""
    Rr, p_auv = R[..., runs], x[:3, runs]
    d_b = _rt(Rr, diver_p[:, runs] - p_auv)
    r = np.sqrt(_dot3(d_b, d_b))
    noise, lost_draw = d[:3], d[3]
    delay = 2.0 * r / c.sound[runs]
    with np.errstate(divide="ignore", invalid="ignore"):
        elevation = np.where(r > 1e-9, np.arcsin(d_b[2] / r), 0.0)
    blind = -elevation > c.blind_el[runs]
    loss = LOSS_A * np.exp(LOSS_B * r) + LOSS_C * np.exp(LOSS_D * r)
    p_loss = 1.0 - (1.0 - np.minimum(np.maximum(loss, 0.0), 0.999)) * c.keep[runs]
    lost = (r > c.max_range[runs]) | blind | (lost_draw < p_loss)
    sigma_angle = c.sigma_angle[runs] * (1.0 + c.inflation[runs] * np.cos(elevation) ** 2)
    r_m = r + (c.sigma_r[runs] + c.sigma_rf[runs] * r) * noise[0]
    az_m = np.arctan2(d_b[1], d_b[0]) + sigma_angle * noise[1]
    el_m = elevation + sigma_angle * noise[2]
    ce = np.cos(el_m)
    d_m = r_m * _stack(ce * np.cos(az_m), ce * np.sin(az_m), np.sin(el_m))
    return p_auv + _r(Rr, d_m), t + delay, lost


def _enqueue(s: _State, runs, n, t_meas, t_arrival, z, lost) -> None:
    free = ~s.q_used[:, runs]
    if not free.any(axis=0).all():
        s.grow_queue()
        free = ~s.q_used[:, runs]
    slot = free.argmax(axis=0)
    s.q_used[slot, runs] = True
    s.q_n[slot, runs] = n
    s.q_t_meas[slot, runs] = t_meas
    s.q_t_arrival[slot, runs] = t_arrival
    s.q_z[:, slot, runs] = z
    s.q_lost[slot, runs] = lost


def _deliver(c: _Consts, s: _State, t: np.ndarray, p_auv: np.ndarray) -> None:
    """Process the events whose acoustic delay has passed, in the order they were sent, each
    only if it is not older than the estimate (sim.loop); p_auv (3, B): the AUV now."""
    if not s.q_used.any():
        return
    ready = s.q_used & (s.q_t_arrival <= t + 1e-9)
    while ready.any():
        runs = np.flatnonzero(ready.any(axis=0))
        slot = np.where(ready, s.q_n, np.iinfo(np.int64).max)[:, runs].argmin(axis=0)
        t_meas = s.q_t_meas[slot, runs]
        fresh = t_meas >= s.tr_t[runs]
        if fresh.any():
            use = runs[fresh]
            _process_fixes(c, s, use, t_meas[fresh], s.q_z[:, slot[fresh], use],
                           s.q_lost[slot[fresh], use], p_auv[:, use])  # fmt: skip
        s.q_used[slot, runs] = False
        ready[slot, runs] = False


# --- estimate: the diver tracker, eq. (1)-(8), and the current observer ----------------------


def _process_fixes(c: _Consts, s: _State, runs, t, z, lost, p_auv) -> None:
    """sim.tracking.process_fix for the given runs at once: predict to the fix time (5), gate
    by the squared Mahalanobis distance, update by (6) in Joseph form as filterpy does; R is
    the filter's (8), or with match_sensor the sensor's at the fix (sim.tracking.sensor_noise,
    the AUV at p_auv)."""
    n = runs.size
    dt = t - s.tr_t[runs]
    F = np.broadcast_to(np.eye(6), (n, 6, 6)).copy()  # Phi, eq. (3)
    F[:, [0, 1, 2], [3, 4, 5]] = dt[:, None]
    x = np.matmul(F, s.tr_x[:, runs].T[:, :, None])[:, :, 0]
    P = 1.0 * np.matmul(np.matmul(F, s.tr_P[:, :, runs].transpose(2, 0, 1)), F.transpose(0, 2, 1))
    P = P + _process_noise(c.q[runs], c.ts[runs], dt)  # Q, eq. (7), every T_s
    R = np.zeros((n, 3, 3))
    R[:, [0, 1, 2], [0, 1, 2]] = c.r_diag[:, runs].T  # eq. (8)
    matched = c.match_sensor[runs] & ~lost
    if matched.any():
        R[matched] = _sensor_noise(c, runs[matched], z[:, matched], p_auv[:, matched])
    y = z.T - x[:, :3]
    S = P[:, :3, :3] + R
    nis = np.einsum("ni,ni->n", y, np.linalg.solve(S, y[:, :, None])[:, :, 0])
    rejected = ~lost & (nis > c.gate[runs])
    accepted = ~lost & ~rejected
    if accepted.any():
        a = accepted
        K = np.matmul(P[a][:, :, :3], np.linalg.inv(S[a]))
        x[a] = x[a] + np.matmul(K, y[a][:, :, None])[:, :, 0]
        I_KH = np.broadcast_to(np.eye(6), (int(a.sum()), 6, 6)).copy()
        I_KH[:, :, :3] -= K
        P[a] = np.matmul(np.matmul(I_KH, P[a]), I_KH.transpose(0, 2, 1)) + np.matmul(
            np.matmul(K, R[a]), K.transpose(0, 2, 1)
        )
    s.tr_x[:, runs] = x.T
    s.tr_P[:, :, runs] = P.transpose(1, 2, 0)
    s.tr_t[runs] = t
    s.tr_fix_t[runs] = np.where(accepted, t, s.tr_fix_t[runs])
    s.n_accepted = s.n_accepted.copy()  # the counts before this step stay a fault's counts
    s.n_rejected = s.n_rejected.copy()
    s.n_missed = s.n_missed.copy()
    s.n_accepted[runs] += accepted
    s.n_rejected[runs] += rejected
    s.n_missed[runs] += lost
    s.g_len[runs[accepted]] = s.g_run[runs[accepted]] = s.g_streak[runs[accepted]] = 0
    if rejected.any():
        _gated(c, s, runs[rejected], t[rejected], z[:, rejected])


def _sensor_noise(c: _Consts, runs, z, p_auv) -> np.ndarray:
    """(n, 3, 3) sim.tracking.sensor_noise of each run's fix z (3, n) seen from p_auv."""
    n = runs.size
    eye = np.broadcast_to(np.eye(3), (n, 3, 3))
    R = eye * np.maximum(c.sigma_xyz[runs] ** 2, MIN_VARIANCE)[:, None, None]  # PAPER
    realistic = c.realistic[runs]
    if realistic.any():
        b = runs[realistic]
        d = (z - p_auv)[:, realistic]
        r = np.maximum(np.sqrt(_dot3(d, d)), 1e-6)
        u = d / r
        sigma_angle = c.sigma_angle[b] * (1.0 + c.inflation[b] * (1.0 - u[2] * u[2]))  # cos^2(el)
        along = (c.sigma_r[b] + c.sigma_rf[b] * r) ** 2
        across = (r * sigma_angle) ** 2
        uu = u.T[:, :, None] * u.T[:, None, :]
        R[realistic] = (
            along[:, None, None] * uu
            + across[:, None, None] * (eye[realistic] - uu)
            + MIN_VARIANCE * eye[realistic]
        )
    return R


def _gated(c: _Consts, s: _State, runs, t, z) -> None:
    """sim.tracking._gated: extend each run's chain of gated fixes, re-initialise on a long
    enough one as at the first fix (sim.tracking._on_a_line, _reinitialised)."""
    n_gated = s.g_len[runs]
    ta, tb = s.g_t[0, runs], s.g_t[1, runs]
    za, zb = s.g_z[:, 0, runs], s.g_z[:, 1, runs]
    full = n_gated >= 2
    rho = (t - tb) / np.where(full, tb - ta, 1.0)
    e = z - zb - rho * (zb - za)
    scale = 1.0 + (1.0 + rho) ** 2 + rho * rho
    on_line = np.sum(e * e / (scale * c.r_diag[:, runs]), axis=0) <= c.gate[runs]
    chain = np.where(full, np.where(on_line, s.g_run[runs] + 1, 2), n_gated + 1)
    s.g_z[:, 0, runs], s.g_t[0, runs] = zb, tb
    s.g_z[:, 1, runs], s.g_t[1, runs] = z, t
    s.g_len[runs] = np.minimum(n_gated + 1, 2)
    s.g_run[runs] = chain
    s.g_streak[runs] += 1
    n = c.reacquire[runs]
    restart = (n > 0) & ((chain >= n) | (s.g_streak[runs] >= ANY_GATED_FACTOR * n))
    if not restart.any():
        return
    b = runs[restart]
    s.tr_x[:, b] = np.concatenate((z[:, restart], np.zeros((3, b.size))))
    P = np.zeros((6, 6, b.size))
    P[np.arange(6), np.arange(6)] = c.p0[:, b]
    s.tr_P[:, :, b] = P
    s.tr_fix_t[b] = t[restart]
    s.g_len[b] = s.g_run[b] = s.g_streak[b] = 0
    s.n_reacquired = s.n_reacquired.copy()
    s.n_reacquired[b] += 1


def _process_noise(q: np.ndarray, ts: np.ndarray, dt: np.ndarray) -> np.ndarray:
    """(n, 6, 6) Q of sim.tracking.accumulated_noise for each run."""
    pp, pv, vv = _accumulated_noise(q, ts, dt)
    Q = np.zeros((dt.size, 6, 6))
    Q[:, _I3, _I3] = pp[:, None]
    Q[:, _I3, _J3] = Q[:, _J3, _I3] = pv[:, None]
    Q[:, _J3, _J3] = vv[:, None]
    return Q


def _accumulated_noise(q: np.ndarray, ts: np.ndarray, dt: np.ndarray):
    """sim.tracking.accumulated_noise (with sample_steps), element-wise."""
    steps = np.isfinite(ts) & (dt > 0.0)
    T = np.where(steps, ts, 0.0)
    n = np.where(steps, np.floor(dt / np.where(steps, ts, 1.0) + SAMPLE_TOLERANCE), 0.0)
    return noise_of_steps(q, T, n, np.maximum(dt - n * T, 0.0))


def _observer(c: _Consts, s: _State, v_ground_b, omega, R) -> tuple[np.ndarray, np.ndarray]:
    """sim.control_kernel.observer_step: forward Euler of the model-based current observer."""
    vr, ch = s.v_r_hat, s.c_hat
    nu = np.concatenate((vr, omega))
    f = c.nominal.m_inv[:3] * (s.tau[:3] - _model_forces(c.nominal, nu, R[2], nu)[:3])  # (10)
    y = v_ground_b - vr - _rt(R, ch)  # innovation y~ = v_g - v_r_hat - R^T V_c_hat
    return vr + c.dt * f + c.l1 * y, ch + c.l2 * _r(R, y)


# --- guide: the path around the diver (11)-(12), (15a) and the heading modes ----------------


@dataclass
class _Reference:
    """sim.control.PathReference, batched."""

    p_d: np.ndarray
    v_ff: np.ndarray
    dpd_dgamma: np.ndarray
    gamma_dot_d: np.ndarray
    gamma_tilde: np.ndarray
    w_t: np.ndarray


def _frame_rate(c: _Consts, s: _State, v_hat: np.ndarray) -> np.ndarray:
    """sim.guidance_kernel.frame_rate: w_t of the target frame, zero for north-aligned frames."""
    if not c.any_diver_frame:
        return np.zeros_like(s.psi_t)
    error = _wrap(np.arctan2(v_hat[1], v_hat[0]) - s.psi_t)
    w = np.minimum(np.maximum(error / c.frame_time, -c.frame_rate_max), c.frame_rate_max)
    moving = np.hypot(v_hat[0], v_hat[1]) > c.frame_min_speed
    return np.where(c.diver_frame & moving, w, 0.0)


def _ray_gamma(c: _Consts, s: _State, p_hat, v_hat, w_t):
    """sim.guidance_kernel.ray_gamma: the path point towards the site and its rate."""
    a, b = c.axis_a, c.axis_b
    cs, sn = np.cos(s.psi_t), np.sin(s.psi_t)
    ex, ey = c.site[0] - p_hat[0], c.site[1] - p_hat[1]
    dx, dy = cs * ex + sn * ey, -sn * ex + cs * ey
    vx, vy = cs * v_hat[0] + sn * v_hat[1], -sn * v_hat[0] + cs * v_hat[1]
    ddx, ddy = -vx + w_t * dy, -vy - w_t * dx
    bx, ay = b * dx, a * dy
    gamma_d = np.where(dx * dx + dy * dy > 1e-12, np.arctan2(ay, bx), s.gamma)
    den = bx * bx + ay * ay + a * b * c.r_reg2
    rate = np.where(den > 1e-12, a * b * (dx * ddy - dy * ddx) / np.maximum(den, 1e-12), 0.0)
    if c.any_fixed_anchor:
        gamma_d = np.where(c.fixed_anchor, c.anchor, gamma_d)
        rate = np.where(c.fixed_anchor, 0.0, rate)
    if c.any_orbit:
        gamma_d = np.where(c.orbit, s.gamma, gamma_d)
        rate = np.where(c.orbit, c.orbit_rate, rate)
    return gamma_d, rate


def _yaw_rotate(psi: np.ndarray, a: np.ndarray) -> np.ndarray:
    """sim.guidance_kernel.yaw_rotated: R_z(psi) a."""
    cs, sn = np.cos(psi), np.sin(psi)
    return _stack(cs * a[0] - sn * a[1], sn * a[0] + cs * a[1], a[2])


def _path_reference(c: _Consts, s: _State, p_hat: np.ndarray, v_hat: np.ndarray) -> _Reference:
    """sim.guidance_kernel.path_reference: FOLLOW on the path in {T}, or the goal of HOLD/GO_TO."""
    w_t = _frame_rate(c, s, v_hat)
    gamma_d, gamma_dot_d = _ray_gamma(c, s, p_hat, v_hat, w_t)
    zero = np.zeros_like(gamma_d)
    cg, sg = np.cos(s.gamma), np.sin(s.gamma)
    p_t = _yaw_rotate(s.psi_t, _stack(c.axis_a * cg, c.axis_b * sg, zero))
    dp = _yaw_rotate(s.psi_t, _stack(-c.axis_a * sg, c.axis_b * cg, zero))
    turn = _stack(-w_t * p_t[1], w_t * p_t[0], zero)  # R_t S(w_t) p_d^t
    p_d = p_hat + p_t + s.offset  # (11)
    v_ff = v_hat + dp * gamma_dot_d + turn + s.offset_rate  # (12)
    gamma_tilde = _wrap(s.gamma - gamma_d)  # (15a)
    if not s.all_follow:
        f = s.follow
        p_d = np.where(f, p_d, s.goal + s.offset)
        v_ff = np.where(f, v_ff, s.offset_rate)
        dp = np.where(f, dp, 0.0)
        gamma_dot_d, gamma_tilde = np.where(f, gamma_dot_d, 0.0), np.where(f, gamma_tilde, 0.0)
    return _Reference(p_d, v_ff, dp, gamma_dot_d, gamma_tilde, w_t)


def _bearing(from_n, to_n, fallback):
    dx, dy = to_n[0] - from_n[0], to_n[1] - from_n[1]
    return np.where(dx * dx + dy * dy < MIN_BEARING_DISTANCE**2, fallback, np.arctan2(dy, dx))


def _heading_target(c: _Consts, s: _State, p, p_d, v_ground_n, p_hat) -> np.ndarray:
    """sim.guidance_kernel.heading_target for each run's R3 mode."""
    hold = s.psi_ref
    modes = s.head_mode
    out = np.empty_like(hold)
    velocity = modes == _HEADING["velocity_then_site"]
    if (sel := (modes == _HEADING["auto"]) | velocity).any():
        d = p - p_d
        distance = np.sqrt(_dot3(d, d))
        facing = _bearing(p, c.site, hold)
        approach = _bearing(p, p_d, facing)
        if velocity.any():
            approach = np.where(velocity, _course(v_ground_n, approach), approach)
        w = np.minimum(np.maximum((distance - c.near) / c.near, 0.0), 1.0)
        out = np.where(sel, _wrap(facing + w * _wrap(approach - facing)), out)
    if (sel := modes == _HEADING["face_site"]).any():
        out = np.where(sel, _bearing(p, c.site, hold), out)
    if (sel := modes == _HEADING["face_diver"]).any():
        out = np.where(sel, _bearing(p, p_hat, hold), out)
    if (sel := modes == _HEADING["along_track"]).any():
        out = np.where(sel, _course(v_ground_n, hold), out)
    return out


def _course(v_ground_n, fallback):
    """sim.guidance_kernel.course: the direction of the velocity over ground, if moving."""
    moving = np.hypot(v_ground_n[0], v_ground_n[1]) > MIN_COURSE_SPEED
    return np.where(moving, np.arctan2(v_ground_n[1], v_ground_n[0]), fallback)


# --- control: outer loop (35)-(36), attitude (21)/(23)/(25)/(34), inner loop (29)/(33) -------


def _outer_loop(c: _Consts, s: _State, ref: _Reference, p, R, c_hat):
    """sim.control_kernel.outer_loop: (v_d, e_p, gamma_dot), V_c replaced by its estimate."""
    d = p - ref.p_d
    e_p = _rt(R, d)  # (13)
    feedback = -c.k_p * d / np.sqrt(1.0 + c.kl2 * _dot3(d, d))  # -lam sigma(k/lam e), (16)
    v_d = _rt(R, feedback - c_hat + ref.v_ff)  # (35)
    excess = np.maximum(np.maximum(np.abs(v_d[0]) / c.limits[0], np.abs(v_d[1]) / c.limits[1]),
                        np.abs(v_d[2]) / c.limits[2])  # fmt: skip
    v_d = np.where(excess > 1.0, v_d / excess, v_d)  # control._limit
    coupling = _dot3(d, ref.dpd_dgamma)
    x = c.k_gt * ref.gamma_tilde
    gamma_dot = ref.gamma_dot_d - c.k_gamma * (
        c.rho_gamma * (x / np.sqrt(1.0 + x * x)) - coupling
    )  # (36)
    return v_d, e_p, np.where(s.follow, gamma_dot, 0.0)


def _attitude_error(c: _Consts, R: np.ndarray, psi_ref: np.ndarray):
    """R_e = R_v^T R_d with R_d = rot_z(psi_ref), eq. (21); V_Theta, eq. (23)/(26)."""
    cs, sn = np.cos(psi_ref), np.sin(psi_ref)
    R0, R1 = R[0], R[1]  # rows: R_e[:, 0] = R0 c + R1 s, R_e[:, 1] = -R0 s + R1 c
    R_e = np.empty_like(R)
    R_e[:, 0], R_e[:, 1], R_e[:, 2] = R0 * cs + R1 * sn, R0 * -sn + R1 * cs, R[2]
    q = c.qqt
    v_theta = q[0] * (1.0 - R_e[0, 0]) + q[1] * (1.0 - R_e[1, 1]) + q[2] * (1.0 - R_e[2, 2])
    return R_e, v_theta


def _attitude_loop(c: _Consts, R_e: np.ndarray) -> np.ndarray:
    """omega_d = K_omega S^{-1}(R_e Q Q^T - Q Q^T R_e^T), eq. (25) / (34)."""
    q0, q1, q2 = c.qqt
    k = c.k_omega
    return _stack(
        k * (R_e[2, 1] * q1 - R_e[1, 2] * q2),
        k * (R_e[0, 2] * q2 - R_e[2, 0] * q0),
        k * (R_e[1, 0] * q0 - R_e[0, 1] * q1),
    )  # fmt: skip


def _filtered_rate(c: _Consts, s: _State, k: int, nu_d: np.ndarray) -> np.ndarray:
    """sim.control_kernel.filtered_rate: low-passed nu_d_dot for the M nu_d_dot term of (29)."""
    zero = np.zeros_like(nu_d)
    if not c.any_ff or k == 0:
        return zero
    raw = (nu_d - s.nu_d_prev) / c.dt
    return np.where(c.use_ff, s.nu_d_dot + c.ff_gain * (raw - s.nu_d_dot), zero)


def _inner_loop(c: _Consts, nu_d, nu_r_hat, R, nu_d_dot) -> np.ndarray:
    """tau = -K_d e_d [+ M nu_d_dot] + D(nu_r) nu_d + C(nu_r) nu_r + g(eta), eq. (29) / (33),
    with the nominal model."""
    tau = _model_forces(c.nominal, nu_r_hat, R[2], nu_d) - c.kd_m * (nu_r_hat - nu_d)
    if c.any_ff:
        tau = np.where(c.use_ff, tau + c.nominal.m * nu_d_dot, tau)
    return tau


def _limit_ratio(c: _Consts, f: np.ndarray, runs=slice(None)) -> np.ndarray:
    return np.maximum(np.maximum(f.max(axis=0) / c.f_max[runs], f.min(axis=0) / c.f_min[runs]),
                      0.0)  # fmt: skip


def _allocate(c: _Consts, tau: np.ndarray):
    """sim.control_kernel.allocate: f = B^+ tau; past a limit keep the moments, scale the forces."""
    f = c.alloc_pinv @ tau
    ratio = _limit_ratio(c, f)
    cut = np.flatnonzero(ratio > 1.0)
    if cut.size:
        f = f.copy()
        f_moment = c.alloc_pinv[:, 3:] @ tau[3:, cut]
        moment_ratio = _limit_ratio(c, f_moment, cut)
        f_force = f[:, cut] - f_moment
        f_max, f_min = c.f_max[cut], c.f_min[cut]
        room = np.where(f_force > 0, f_max - f_moment, f_min - f_moment)
        with np.errstate(divide="ignore", invalid="ignore"):
            scales = np.where(f_force != 0.0, room / f_force, np.inf)
            scaled = f_moment + np.minimum(1.0, scales.min(axis=0)) * f_force
            f[:, cut] = np.where(moment_ratio >= 1.0, f_moment / moment_ratio, scaled)
    return f, c.alloc @ f, ratio


# --- integrate: guidance, diver and current --------------------------------------------------


def _advance_guidance(c: _Consts, s: _State, psi_target, gamma_dot, w_t) -> None:
    """sim.guidance.advance: gamma by (36), psi_t, the slewed heading, the decaying offset."""
    turn = np.minimum(np.maximum(_wrap(psi_target - s.psi_ref), -c.max_turn), c.max_turn)
    if s.any_offset:
        _offset_step(c, s)
    s.gamma = s.gamma + gamma_dot * c.dt
    s.psi_ref = _wrap(s.psi_ref + turn)
    if c.any_diver_frame:
        s.psi_t = _wrap(s.psi_t + w_t * c.dt)


def _offset_step(c: _Consts, s: _State) -> None:
    """sim.guidance._offset_step: critically damped decay of the transition offset."""
    off, rate, w, dt = s.offset, s.offset_rate, c.blend_w, c.dt
    small = _dot3(off, off) + _dot3(rate, rate) < 1e-12
    rate = rate - dt * (w * w * off + 2.0 * w * rate)
    speed = np.sqrt(_dot3(rate, rate))
    rate = np.where(speed > TRANSITION_SPEED, rate * (TRANSITION_SPEED / speed), rate)
    s.offset = np.where(small, 0.0, off + dt * rate)
    s.offset_rate = np.where(small, 0.0, rate)
    s.refresh()


def _step_diver(c: _Consts, s: _State, k: int, t: np.ndarray) -> None:
    """sim.diver.step_diver: constant, scripted or wandering, depth kept in its bounds."""
    v = s.diver_v
    if c.any_scripted:
        leg = np.minimum((t >= c.leg_end).sum(axis=0), np.maximum(c.n_legs - 1, 0))
        v = np.where(c.scripted, c.leg_v[:, leg, np.arange(c.n)], v)
    p = s.diver_p + v * c.dt
    out = ~((c.depth_min <= p[2]) & (p[2] <= c.depth_max))
    p[2] = np.where(out, np.minimum(np.maximum(p[2], c.depth_min), c.depth_max), p[2])
    v = _stack(v[0], v[1], np.where(out, 0.0, v[2]))
    a = s.diver_a
    if c.any_wander:
        p, v, a = (
            np.where(c.wander, w, o) for w, o in zip(_wander(c, s, k), (p, v, a), strict=True)
        )
    s.diver_p, s.diver_v, s.diver_a = p, v, a


def _wander(c: _Consts, s: _State, k: int):
    """sim.diver._wander with draw k of the DIVER stream."""
    a = c.decay * s.diver_a + c.wander_noise * s.step_draws[Source.DIVER][:, k % _BLOCK]
    a[2] *= 0.3
    v = s.diver_v + a * c.dt
    speed = np.sqrt(_dot3(v, v))
    with np.errstate(divide="ignore", invalid="ignore"):
        v = np.where(speed > c.speed_max, v * (c.speed_max / speed), v)
    p = s.diver_p + v * c.dt
    out = ~((c.depth_min <= p[2]) & (p[2] <= c.depth_max))
    p[2] = np.where(out, np.minimum(np.maximum(p[2], c.depth_min), c.depth_max), p[2])
    v[2] = np.where(out, 0.0, v[2])
    a[2] = np.where(out, -a[2], a[2])
    return p, v, a


def _step_current(c: _Consts, s: _State, k: int) -> None:
    """sim.ocean.step_current: constant, or Gauss-Markov with draw k of the CURRENT stream."""
    if not c.any_varying:
        s.current = c.c_mean
        return
    noise = c.c_noise * s.step_draws[Source.CURRENT][:, k % _BLOCK]
    noise[2] *= 0.2
    varied = c.c_mean + c.c_decay * (s.current - c.c_mean) + noise
    s.current = np.where(c.varying, varied, c.c_mean)


# --- one step, and the whole batch ----------------------------------------------------------


def _faulty(x: np.ndarray, s: _State) -> np.ndarray | None:
    """(B,) True where sim.loop.fault_of finds a fault in x (13, B) or the observer's
    estimates (not finite, or too fast); None when no run has one (the common case)."""
    speeds = np.abs(x[7:13])
    estimates = np.abs(np.concatenate((s.v_r_hat, s.c_hat)))
    if (
        speeds.max() <= MAX_SPEED
        and math.isfinite(x[:7].sum())
        and estimates.max() <= MAX_SPEED  # False for NaN
    ):
        return None
    return (
        ~(speeds.max(axis=0) <= MAX_SPEED)
        | ~np.isfinite(x[:7]).all(axis=0)
        | ~(estimates.max(axis=0) <= MAX_SPEED)
    )


def _step(c: _Consts, s: _State, k: int, log: bool) -> tuple[np.ndarray, dict | None]:
    """sim.loop.step for every run: the state moves to k + 1; returns x at k + 1 (the caller
    checks it for faults) and, if `log`, the signals of the step (sim.log.SIGNALS) at t."""
    t = k * c.dt
    x = s.x
    R = _quat_to_rot(x[3:7])
    omega = x[10:13]
    v_ground_b = x[7:10] + _rt(R, s.current)

    # sense
    if s.step_draws and k % _BLOCK == 0:
        _refill_step_draws(c, s, k)
    dvl = _dvl(c, s, k, v_ground_b)
    _ping(c, s, t, x, R)
    _deliver(c, s, t, x[:3])

    # estimate
    s.v_r_hat, s.c_hat = _observer(c, s, dvl, omega, R)
    p_hat = s.tr_x[:3] + s.tr_x[3:] * (t - s.tr_t)
    v_hat = s.tr_x[3:]

    # guide
    ref = _path_reference(c, s, p_hat, v_hat)
    psi_target = _heading_target(c, s, x[:3], ref.p_d, _r(R, dvl), p_hat)

    # control
    v_d, e_p, gamma_dot = _outer_loop(c, s, ref, x[:3], R, s.c_hat)
    R_e, v_theta = _attitude_error(c, R, s.psi_ref)
    nu_d = np.concatenate((v_d, _attitude_loop(c, R_e)))
    nu_r_hat = np.concatenate((dvl - _rt(R, s.c_hat), omega))
    nu_d_dot = _filtered_rate(c, s, k, nu_d)
    thrust, tau, ratio = _allocate(c, _inner_loop(c, nu_d, nu_r_hat, R, nu_d_dot))

    signals = None
    if log:
        signals = dict(t=t, x=x, R=R, v_ground_b=v_ground_b, p_hat=p_hat, v_hat=v_hat, ref=ref,
                       e_p=e_p, R_e=R_e, v_theta=v_theta, nu_d=nu_d, tau=tau, thrust=thrust,
                       ratio=ratio)  # fmt: skip
        signals = _signals(c, s, signals)

    # integrate
    x_next = _rk4(c, x, tau, s.current)
    _advance_guidance(c, s, psi_target, gamma_dot, ref.w_t)
    _step_diver(c, s, k, t)
    _step_current(c, s, k)
    s.x, s.tau, s.nu_d_prev, s.nu_d_dot = x_next, tau, nu_d, nu_d_dot
    s.saturated = s.saturated + (ratio > 1.0)
    return x_next, signals


def _signals(c: _Consts, s: _State, o: dict) -> dict[str, np.ndarray]:
    """The columns of sim.log.COLUMNS at t, from the step's values (before integration)."""
    x, R, ref, t = o["x"], o["R"], o["ref"], o["t"]
    theta = -np.arcsin(np.minimum(np.maximum(R[2, 0], -1.0), 1.0))  # frames.euler_zyx
    dt = t - s.tr_t
    P = s.tr_P
    d, cpv, dv = P[_I3, _I3], P[_I3, _J3], P[_J3, _J3]
    pp, _, vv = _accumulated_noise(c.q, c.ts, dt)
    var_p = d + 2.0 * dt * cpv + dt * dt * dv + pp  # covariance_diag_at
    var_v = dv + vv
    gamma_d = s.gamma - ref.gamma_tilde
    p_d_site = o["p_hat"] + _yaw_rotate(
        s.psi_t, _stack(c.axis_a * np.cos(gamma_d), c.axis_b * np.sin(gamma_d), 0.0 * gamma_d)
    )
    if not s.all_follow:
        p_d_site = np.where(s.follow, p_d_site, s.goal)
    k_gt, gt = c.k_gt, ref.gamma_tilde
    e_p = o["e_p"]
    v_p = 0.5 * _dot3(e_p, e_p) + c.rho_gamma * (
        (np.sqrt(1.0 + k_gt * k_gt * gt * gt) - 1.0) / k_gt
    )  # control.path_lyapunov, eq. (18)
    R_e = o["R_e"]
    trace = R_e[0, 0] + R_e[1, 1] + R_e[2, 2]
    att = np.arccos(np.minimum(1.0, np.maximum(-1.0, (trace - 1.0) / 2.0)))
    rel = x[:3] - s.diver_p
    xyz = ("x", "y", "z")
    out = {"t": t}
    vectors = {
        "": x[:3],
        "diver_": s.diver_p,
        "diver_v": s.diver_v,
        "diver_hat_": o["p_hat"],
        "diver_hat_v": o["v_hat"],
        "diver_var_": var_p,
        "diver_var_v": var_v,
        "p_d_": ref.p_d,
        "p_d_site_": p_d_site,
        "e_p_": e_p,
        "current_": s.current,
        "current_hat_": s.c_hat,
    }
    for prefix, value in vectors.items():
        out.update({prefix + a: value[i] for i, a in enumerate(xyz)})
    for names, value in (("phi theta psi", (np.arctan2(R[2, 1], R[2, 2]), theta,
                                            np.arctan2(R[1, 0], R[0, 0]))),
                         ("u v w", o["v_ground_b"]), ("p q r", x[10:13]),
                         ("u_d v_d w_d", o["nu_d"][:3]), ("p_ref q_ref r_ref", o["nu_d"][3:]),
                         ("tau_X tau_Y tau_Z tau_K tau_M tau_N", o["tau"]),
                         (" ".join(f"thrust_{i}" for i in range(1, 9)), o["thrust"])):  # fmt: skip
        out.update(zip(names.split(), value, strict=True))
    out.update(
        gamma=s.gamma, gamma_d=gamma_d, gamma_tilde=gt, v_p=v_p, attitude_error=att,
        psi_ref=s.psi_ref, psi_t=s.psi_t, v_theta=o["v_theta"], saturation=o["ratio"],
        saturated_steps=s.saturated, range=np.sqrt(_dot3(rel, rel)), fix_age=t - s.tr_fix_t,
        reacquisitions=s.n_reacquired, manoeuvre_probability=np.zeros(c.n),
        r_sigma=np.sqrt(np.mean(c.r_diag, axis=0)),
        position_mode=s.pos_mode, heading_mode=s.head_mode,
    )  # fmt: skip
    return out


@dataclass
class _Store:
    """The logged rows of every run: data[run, row, column]."""

    data: np.ndarray
    columns: tuple[str, ...]
    capacity: np.ndarray  # rows of each run's Log, as Log.with_capacity gives

    @staticmethod
    def of(c: _Consts, columns: tuple[str, ...]) -> _Store:
        capacity = c.n_steps // c.log_every + 1
        data = np.full((c.n, int(capacity.max()), len(columns)), np.nan)
        return _Store(data, columns, capacity)

    def record(self, c: _Consts, k: int, signals: dict, mask: np.ndarray) -> None:
        missing = [name for name in self.columns if name not in signals]
        if missing:
            raise KeyError(f"sim.batch computes no signal for the log columns {missing}")
        rows = np.stack([np.broadcast_to(signals[name], (c.n,)) for name in self.columns])
        mask = np.broadcast_to(mask, (c.n,))
        self.data[c.run[mask], k // c.log_every[mask]] = rows[:, mask].T

    def log(self, run: int, n: int) -> Log:
        data = self.data[run, : self.capacity[run]]
        if self.columns == COLUMNS:
            return Log(data, max(len(data), 1_000_000), n)
        return _PartialLog(data, max(len(data), 1_000_000), n, self.columns)


class _PartialLog(Log):
    """A Log of some of the columns, for metrics; reading another column is a KeyError."""

    def __init__(self, data: np.ndarray, max_rows: int, n: int, columns: tuple[str, ...]):
        super().__init__(data, max_rows, n)
        self.index = {name: i for i, name in enumerate(columns)}

    def _at(self, name: str) -> int:
        if name not in self.index:
            raise KeyError(f"sim.batch keeps no column {name!r} for metrics (_METRIC_COLUMNS)")
        return self.index[name]

    def rows(self) -> np.ndarray:
        raise KeyError("sim.batch keeps only the metrics' columns (_METRIC_COLUMNS)")

    def column(self, name: str) -> np.ndarray:
        return self.data[: self.n, self._at(name)]

    def columns(self, *names: str) -> np.ndarray:
        return self.data[: self.n, [self._at(name) for name in names]]


def scalar_only(p: SimParams) -> str | None:
    """What of p this engine does not implement (`_simulate` runs such a run through the
    scalar loop, sim.runner, so it still gives that run's numbers), or None."""
    if p.sensors.localisation is not Localisation.USBL:
        return f"sensors.localisation = {p.sensors.localisation.value!r} (only 'usbl' is batched)"
    if p.filter.kind != TrackerKind.CV:
        return f"filter.kind = {TrackerKind(p.filter.kind).value!r} (only 'cv' is batched)"
    return None


def _part(progress: Hook, start: float, share: float) -> Hook:
    """The hook of a part of the batch: its fraction f is start + share f of the whole."""
    return None if progress is None else (lambda f: progress(start + share * f))


def _scalar_run(p: SimParams, progress: Hook) -> BatchRun:
    """sim.runner.run of one run, with the tracker's counts as the batch reports them (at
    the end, or before the step that faulted)."""
    trackers = collections.deque([init_state(p).tracker], maxlen=2)
    try:
        log = run(p, progress, lambda outputs: trackers.append(outputs.tracker))
    except SimulationError as error:
        tracker = trackers[0] if len(trackers) == 2 else trackers[-1]
        return BatchRun(None, str(error), tracker.n_accepted, tracker.n_rejected, tracker.n_missed)
    tracker = trackers[-1]
    return BatchRun(log, None, tracker.n_accepted, tracker.n_rejected, tracker.n_missed)


def _simulate(ps: list[SimParams], columns: tuple[str, ...], progress: Hook = None):
    scalar_runs = [i for i, p in enumerate(ps) if scalar_only(p)]
    if scalar_runs:
        share = 1.0 / len(ps)  # of the whole, per run
        scalar = {i: _scalar_run(ps[i], _part(progress, n * share, share))
                  for n, i in enumerate(scalar_runs)}  # fmt: skip
        done = len(scalar_runs) * share
        batched = [p for i, p in enumerate(ps) if i not in scalar]
        rest = iter(_simulate(batched, columns, _part(progress, done, 1.0 - done)))
        if progress is not None and not batched:
            progress(1.0)
        return [scalar[i] if i in scalar else next(rest) for i in range(len(ps))]
    if not ps:
        return []
    c = _Consts(ps)
    s = _State(ps, c)
    store = _Store.of(c, columns)
    results: list[BatchRun | None] = [None] * len(ps)
    if (idle := c.n_steps <= 0).any():  # no step: the runner's empty log
        for j in np.flatnonzero(idle):
            results[j] = BatchRun(store.log(int(j), 0), None)
        c, s = c.take(np.flatnonzero(~idle)), s.take(np.flatnonzero(~idle))
    k = 0
    total = max(int(c.n_steps.max()) if c.n else 0, 1)
    every = max(1, min(HOOK_EVERY, total // 100))
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):  # as float code: silent
        while c.n:
            if progress is not None and k % every == 0:
                progress(k / total)
            c, s, k = _advance(c, s, k, store, results)
    if progress is not None:
        progress(1.0)
    return results  # type: ignore[return-value]


def _advance(c: _Consts, s: _State, k: int, store: _Store, results: list):
    """Step k of every run; the runs that end or fault leave the batch with their result."""
    counts = (s.n_accepted, s.n_rejected, s.n_missed)  # before this step's fixes
    log_mask = k % c.log_every == 0 if c.log_every_varies else k % c.log_every[0] == 0
    x_next, signals = _step(c, s, k, bool(np.any(log_mask)))
    if signals is not None:
        store.record(c, k, signals, log_mask)
    bad = _faulty(x_next, s)
    if bad is None and k + 1 < c.min_steps:
        return c, s, k + 1
    ended = k + 1 >= c.n_steps
    bad = np.zeros(c.n, bool) if bad is None else bad
    done = np.flatnonzero(bad | ended)
    for j in done:
        if bad[j]:  # the runner raises after logging the step, with the state before it
            fault = fault_of(x_next[:, j], s.v_r_hat[:, j], s.c_hat[:, j])
            text = f"t = {float(k * c.dt[j]):.2f} s: {fault}"
            results[c.run[j]] = BatchRun(None, text, *(int(a[j]) for a in counts))
        else:
            n_rows = -(-int(c.n_steps[j]) // int(c.log_every[j]))
            totals = (int(a[j]) for a in (s.n_accepted, s.n_rejected, s.n_missed))
            results[c.run[j]] = BatchRun(store.log(int(c.run[j]), n_rows), None, *totals)
    keep = np.setdiff1d(np.arange(c.n), done)
    return c.take(keep), s.take(keep), k + 1

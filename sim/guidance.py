"""Guidance: cooperation modes R1-R3 (paper Section III-A) and the path around the diver.

Target frame {T} (eq. 11-12): origin at the estimated diver position. NORTH keeps its axes
on {N} (R_t = I, w_t = 0: the diver has no attitude of its own, paper Section II-B). DIVER
turns it about the vertical with the diver's estimated swimming direction: R_t = R_z(psi_t),
psi_t a guidance state turning at w_t = sat(wrap(atan2(v_t) - psi_t) / frame_time_s,
frame_rate_max) (zero below frame_min_speed, where a swimming direction is undefined), so
w_t is exactly the rate of R_t that (12) and (35) need. {T} starts aligned with {N}.

The path p_d^t(gamma) lies in the diver's horizontal plane: the circle r_safe [cos, sin, 0]
or the ellipse [a cos gamma, b sin gamma, 0] (Section VI: "e.g., ellipses"). gamma_d is the
path point on the ray from the diver towards the mission site p_m (for the circle, the
point closest to the site, Section VI) or, with the FIXED anchor, a constant angle in {T}
(90 deg: beside the diver's right shoulder when {T} turns with the diver); the ORBIT anchor
moves gamma_d on at orbit_rate, so the AUV circles the diver (the motion that makes a
range-only estimate observable, paper Fig. 3).

Position modes: FOLLOW (R1, eq. 11-12 with the path), HOLD and GO_TO (R2, a fixed point).
Heading modes (R3): AUTO (Section VI: towards p_d while approaching, then face the site),
VELOCITY_THEN_SITE (the same schedule with the heading along the velocity over ground while
approaching, as Section VI and Fig. 6 state it), FACE_SITE, FACE_DIVER, ALONG_TRACK. Roll
and pitch references are zero.

Transitions are bumpless (beyond the paper): at a mode change the jumps between the old and
the new reference position and velocity become an offset that decays as a critically damped
second-order system (time constant blend_time, rate at most TRANSITION_SPEED), so p_d and
its rate stay continuous; the heading reference slews at heading_rate_max.

The path reference and the heading target are compiled (`sim.guidance_kernel`, the code the
loop runs); the functions here call it with the params' own types.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from sim.control import PathReference
from sim.frames import wrap_angle
from sim.params import (
    GuidanceParams,
    HeadingMode,
    PositionMode,
)

TRANSITION_SPEED = 0.3  # m/s, the fastest a transition offset shrinks
MIN_COURSE_SPEED = 0.1  # m/s: slower than this a course is not defined
MIN_BEARING_DISTANCE = 0.5  # m: closer than this a bearing is not defined; hold heading
_ZERO = np.zeros(3)
_ZERO.setflags(write=False)
Vector = np.ndarray | Sequence[float]  # an {N} vector


class GuidanceState(NamedTuple):
    position_mode: PositionMode
    heading_mode: HeadingMode
    gamma: float  # path parameter, rad (not wrapped)
    goal_n: np.ndarray  # HOLD / GO_TO point
    offset_n: np.ndarray  # transition offset added to the reference position
    offset_rate_n: np.ndarray  # its rate, added to the reference velocity
    psi_ref: float  # slewed heading reference, rad
    p_d_last_n: np.ndarray  # last reference position and velocity, for bumpless switching
    v_ff_last_n: np.ndarray
    psi_t: float = 0.0  # rad, heading of the target frame {T}: R_t = R_z(psi_t)


def ellipse_point(a: float, b: float, gamma: float) -> tuple[np.ndarray, np.ndarray]:
    """p_d^t(gamma) = [a cos gamma, b sin gamma, 0] and its derivative in gamma."""
    p, dp = kernels().ellipse(a, b, gamma)
    return np.array(p), np.array(dp)


def path_axes(gp: GuidanceParams) -> tuple[float, float]:
    """Semi-axes (a, b) of the path along {T}'s x and y (a = b = r_safe for the circle)."""
    return gp.axes


def yaw_rotate(psi: float, a: Vector) -> np.ndarray:
    """R_z(psi) a (frames.rot_z), written out: R_t of the target frame."""
    return np.array(kernels().yaw_rotated(psi, float(a[0]), float(a[1]), float(a[2])))


def start_gamma(
    gp: GuidanceParams, psi_t: float, p_n: np.ndarray, p_t_hat_n: np.ndarray, fallback: float
) -> float:
    """gamma of the path point on the ray from the diver to p_n (on the circle, the point
    closest to p_n): where following starts (paper Fig. 6, phase 1)."""
    k = kernels()
    dx, dy = k.in_target_frame(psi_t, float(p_n[0] - p_t_hat_n[0]), float(p_n[1] - p_t_hat_n[1]))
    return k.ray_angle(*gp.axes, dx, dy, fallback)


def site_gamma(
    site_n: np.ndarray, p_t_n: np.ndarray, v_t_n: np.ndarray, fallback: float, r_reg: float
) -> tuple[float, float]:
    """(gamma_d, gamma_dot_d) on a circle in a north-aligned {T}: `ray_gamma` with a = b."""
    return ray_gamma(site_n, p_t_n, v_t_n, fallback, r_reg, (1.0, 1.0), 0.0, 0.0)


def ray_gamma(
    site_n: Vector,
    p_t_n: Vector,
    v_t_n: Vector,
    fallback: float,
    r_reg: float,
    axes: tuple[float, float],
    psi_t: float,
    w_t: float,
) -> tuple[float, float]:
    """(gamma_d, gamma_dot_d): the path point on the ray from the diver to a fixed site, and
    its rate for a diver moving at v_t in a frame turning at w_t.

    With d = R_t^T (p_m - p_t) in {T}: gamma_d = atan2(a d_y, b d_x) (on the circle, the
    point closest to the site, Section VI), d_dot = -R_t^T v_t - S(w_t) d, and
    gamma_dot_d = a b (d_x d_y' - d_y d_x') / (b^2 d_x^2 + a^2 d_y^2 + a b r_reg^2).

    Beyond the paper: the rate is regularised by r_reg, so it stays bounded (below
    |v_t| / (2 r_reg) on the circle) when the diver swims over the site, where the point is
    undefined; 25 m from the site and r_reg = 4 m it differs by 2.5 %. r_reg = 0 is exact,
    and gives rate 0 with the diver right over the site (where it would be 0/0).
    (`sim.guidance_kernel.ray_gamma`.)
    """
    a, b = axes
    return kernels().ray_gamma(
        np.asarray(site_n, float), np.asarray(p_t_n, float), np.asarray(v_t_n, float),
        fallback, r_reg, a, b, psi_t, w_t,
    )  # fmt: skip


def initial_guidance(
    gp: GuidanceParams, p_n: np.ndarray, psi: float, p_t_hat_n: np.ndarray
) -> GuidanceState:
    """Start in the configured modes; FOLLOW starts at the closest point of the path
    (paper Fig. 6, phase 1) with no offset."""
    gamma = start_gamma(gp, 0.0, p_n, p_t_hat_n, 0.0)
    goal = np.array(gp.site_n, float) if gp.position_mode is PositionMode.GO_TO else p_n.copy()
    zero = np.zeros(3)
    return GuidanceState(
        position_mode=gp.position_mode,
        heading_mode=gp.heading_mode,
        gamma=gamma,
        goal_n=goal,
        offset_n=zero,
        offset_rate_n=zero,
        psi_ref=psi,
        p_d_last_n=p_n,
        v_ff_last_n=zero,
    )


def switch_position_mode(
    gp: GuidanceParams,
    gs: GuidanceState,
    mode: PositionMode,
    p_n: np.ndarray,
    site_n: np.ndarray,
    p_t_hat_n: np.ndarray,
    v_t_hat_n: np.ndarray,
    goal_n: np.ndarray | None = None,
) -> GuidanceState:
    """Change R1/R2 mode; the reference position and velocity stay where they were."""
    if mode is PositionMode.HOLD:
        goal = p_n.copy()
    elif mode is PositionMode.GO_TO:
        goal = np.array(gp.site_n if goal_n is None else goal_n, float)
    else:
        goal = gs.goal_n
    zero = np.zeros(3)
    gamma = start_gamma(gp, gs.psi_t, p_n, p_t_hat_n, gs.gamma)
    new = gs._replace(
        position_mode=mode, gamma=gamma, goal_n=goal, offset_n=zero, offset_rate_n=zero
    )
    ref = path_reference(gp, new, site_n, p_t_hat_n, v_t_hat_n)
    return new._replace(
        offset_n=gs.p_d_last_n - ref.p_d_n, offset_rate_n=gs.v_ff_last_n - ref.v_ff_n
    )


def path_reference(
    gp: GuidanceParams,
    gs: GuidanceState,
    site_n: np.ndarray,
    p_t_hat_n: np.ndarray,
    v_t_hat_n: np.ndarray,
) -> PathReference:
    """The reference of the outer loop in the current position mode: (11)-(12) and (15a) on
    the path in FOLLOW, the goal in HOLD and GO_TO (`sim.guidance_kernel.path_reference`)."""
    k = kernels()
    out = np.empty(k.REFERENCE_SIZE)
    gamma_dot_d, gamma_tilde, w_t = k.path_reference(
        gp.vector, gs.position_mode is PositionMode.FOLLOW, gs.gamma, gs.psi_t, gs.goal_n,
        gs.offset_n, gs.offset_rate_n, np.asarray(site_n, float), p_t_hat_n, v_t_hat_n, out,
    )  # fmt: skip
    return reference_of(out, gamma_dot_d, gamma_tilde, w_t)


def reference_of(out: np.ndarray, gamma_dot_d: float, gamma_tilde: float, w_t: float):
    """The PathReference the compiled path reference wrote into `out`."""
    k = kernels()
    return PathReference(
        p_d_n=out[k.P_D : k.V_FF],
        v_ff_n=out[k.V_FF : k.DPD_DGAMMA],
        dpd_dgamma_n=out[k.DPD_DGAMMA : k.REFERENCE_SIZE],
        gamma_dot_d=gamma_dot_d,
        gamma_tilde=gamma_tilde,
        w_t=w_t,
    )


def site_point(gp: GuidanceParams, gs: GuidanceState, gamma_d: float, p_t_hat_n: np.ndarray):
    """p_d(gamma_d), the path point closest to the mission site; the goal in R2 modes."""
    if gs.position_mode is not PositionMode.FOLLOW:
        return gs.goal_n
    k = kernels()
    p_rel, _ = k.ellipse(*gp.axes, gamma_d)
    return p_t_hat_n + np.array(k.yaw_rotated(gs.psi_t, *p_rel))


def _offset_step(
    gp: GuidanceParams, offset_n: np.ndarray, rate_n: np.ndarray, dt: float
) -> tuple[np.ndarray, np.ndarray]:
    """Critically damped decay of the offset: d2/dt2 = -w^2 offset - 2 w rate, w = 1/blend_time,
    with |rate| capped at TRANSITION_SPEED (semi-implicit Euler); below a micrometre it is 0."""
    settled = offset_n is _ZERO and rate_n is _ZERO  # as it returns them: most steps
    if settled or float(offset_n @ offset_n + rate_n @ rate_n) < 1e-12:
        return _ZERO, _ZERO
    w = 1.0 / gp.blend_time
    rate = rate_n - dt * (w * w * offset_n + 2.0 * w * rate_n)
    speed = math.sqrt(float(rate @ rate))
    if speed > TRANSITION_SPEED:
        rate = rate * (TRANSITION_SPEED / speed)
    return offset_n + dt * rate, rate


HEADING_CODES = {mode: i for i, mode in enumerate(HeadingMode)}  # the kernel's heading codes


def heading_target(
    gp: GuidanceParams,
    gs: GuidanceState,
    p_n: Vector,
    p_d_n: Vector,
    v_ground_n: Vector,
    p_t_hat_n: Vector,
    site_n: Vector,
) -> float:
    """The heading the current R3 mode asks for (before slewing;
    `sim.guidance_kernel.heading_target`)."""
    return kernels().heading_target(
        gp.vector, HEADING_CODES[gs.heading_mode], gs.psi_ref,
        *(np.asarray(v, float) for v in (p_n, p_d_n, v_ground_n, p_t_hat_n, site_n)),
    )  # fmt: skip


def advance(
    gp: GuidanceParams,
    gs: GuidanceState,
    psi_target: float,
    gamma_dot: float,
    ref: PathReference,
    dt: float,
) -> GuidanceState:
    """Integrate gamma (eq. 36) and psi_t (at w_t), slew the heading reference, decay the
    offset."""
    max_turn = gp.heading_rate_max * dt
    turn = min(max(wrap_angle(psi_target - gs.psi_ref), -max_turn), max_turn)
    offset, offset_rate = _offset_step(gp, gs.offset_n, gs.offset_rate_n, dt)
    return GuidanceState(
        position_mode=gs.position_mode,
        heading_mode=gs.heading_mode,
        gamma=gs.gamma + gamma_dot * dt,
        goal_n=gs.goal_n,
        offset_n=offset,
        offset_rate_n=offset_rate,
        psi_ref=wrap_angle(gs.psi_ref + turn),
        p_d_last_n=ref.p_d_n,
        v_ff_last_n=ref.v_ff_n,
        psi_t=wrap_angle(gs.psi_t + ref.w_t * dt),
    )


@functools.cache
def kernels():
    """sim.guidance_kernel, imported by the first use: numba is spared to a process that
    never steps, such as the console's front."""
    from sim import guidance_kernel

    return guidance_kernel

"""Guidance: cooperation modes R1-R3 (paper Section III-A) and the path around the diver.

Target frame {T}: origin at the estimated diver position, axes aligned with {N} (R_t = I,
w_t = 0: the diver has no attitude of its own, paper Section II-B). The path is the circle
p_d^t(gamma) = r_safe [cos gamma, sin gamma, 0] in the diver's horizontal plane, and gamma_d
parameterises its point closest to the mission site p_m (Section VI).

Position modes: FOLLOW (R1, eq. 11-12 with the path), HOLD and GO_TO (R2, a fixed point).
Heading modes (R3): AUTO (Section VI: along the motion while approaching, then face the
site), FACE_SITE, FACE_DIVER, ALONG_TRACK. Roll and pitch references are zero.

Transitions are bumpless (beyond the paper): at a mode change the jumps between the old and
the new reference position and velocity become an offset that decays as a critically damped
second-order system (time constant blend_time, rate at most TRANSITION_SPEED), so p_d and
its rate stay continuous; the heading reference slews at heading_rate_max.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from sim.control import PathReference
from sim.frames import wrap_angle
from sim.params import GuidanceParams, HeadingMode, PositionMode

TRANSITION_SPEED = 0.3  # m/s, the fastest a transition offset shrinks
_MIN_BEARING_DISTANCE = 0.5  # m: closer than this a bearing is not defined; hold heading
_ZERO = np.zeros(3)
_ZERO.setflags(write=False)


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


def circle_point(r: float, gamma: float) -> tuple[np.ndarray, np.ndarray]:
    """p_d^t(gamma) and dp_d^t/dgamma of the circular path."""
    c, s = math.cos(gamma), math.sin(gamma)
    return np.array([r * c, r * s, 0.0]), np.array([-r * s, r * c, 0.0])


def closest_gamma(point_n: np.ndarray, centre_n: np.ndarray, fallback: float) -> float:
    """gamma of the circle point closest (horizontally) to point_n."""
    dx, dy = point_n[0] - centre_n[0], point_n[1] - centre_n[1]
    return math.atan2(dy, dx) if dx * dx + dy * dy > 1e-12 else fallback


def site_gamma(
    site_n: np.ndarray, p_t_n: np.ndarray, v_t_n: np.ndarray, fallback: float, r_reg: float
) -> tuple[float, float]:
    """(gamma_d, gamma_dot_d): the angle of the site seen from the diver and its rate for a
    fixed site and a diver moving at v_t (d/dt atan2(dy, dx) with d = p_m - p_t).

    Beyond the paper: the rate is regularised, (dy v_x - dx v_y) / (rho^2 + r_reg^2), so it
    stays below |v_t| / (2 r_reg) when the diver swims over the site (where the closest point
    is undefined); 25 m from the site and r_reg = 4 m it differs by 2.5 %. r_reg = 0 is (12).
    """
    dx, dy = site_n[0] - p_t_n[0], site_n[1] - p_t_n[1]
    rho2 = dx * dx + dy * dy
    gamma_d = math.atan2(dy, dx) if rho2 > 1e-12 else fallback
    return gamma_d, (dy * v_t_n[0] - dx * v_t_n[1]) / (rho2 + r_reg * r_reg)


def initial_guidance(
    gp: GuidanceParams, p_n: np.ndarray, psi: float, p_t_hat_n: np.ndarray
) -> GuidanceState:
    """Start in the configured modes; FOLLOW starts at the closest point of the path
    (paper Fig. 6, phase 1) with no offset."""
    gamma = closest_gamma(p_n, p_t_hat_n, 0.0)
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
    gamma = closest_gamma(p_n, p_t_hat_n, gs.gamma)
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
    """The reference of the outer loop in the current position mode."""
    if gs.position_mode is not PositionMode.FOLLOW:
        return PathReference(
            p_d_n=gs.goal_n + gs.offset_n,
            v_ff_n=gs.offset_rate_n,
            dpd_dgamma_n=_ZERO,
            gamma_dot_d=0.0,
            gamma_tilde=0.0,
        )
    gamma_d, gamma_dot_d = site_gamma(site_n, p_t_hat_n, v_t_hat_n, gs.gamma, gp.site_rate_radius)
    p_t, dp_dgamma = circle_point(gp.r_safe, gs.gamma)
    p_d = p_t_hat_n + p_t + gs.offset_n  # (11), R_t = I
    v_ff = v_t_hat_n + dp_dgamma * gamma_dot_d + gs.offset_rate_n  # (12) at gamma_dot_d, w_t = 0
    gamma_tilde = wrap_angle(gs.gamma - gamma_d)  # (15a) on the circle
    return PathReference(
        p_d_n=p_d,
        v_ff_n=v_ff,
        dpd_dgamma_n=dp_dgamma,
        gamma_dot_d=gamma_dot_d,
        gamma_tilde=gamma_tilde,
    )


def site_point(gp: GuidanceParams, gs: GuidanceState, gamma_d: float, p_t_hat_n: np.ndarray):
    """p_d(gamma_d), the path point closest to the mission site; the goal in R2 modes."""
    if gs.position_mode is not PositionMode.FOLLOW:
        return gs.goal_n
    return p_t_hat_n + circle_point(gp.r_safe, gamma_d)[0]


def _offset_step(
    gp: GuidanceParams, offset_n: np.ndarray, rate_n: np.ndarray, dt: float
) -> tuple[np.ndarray, np.ndarray]:
    """Critically damped decay of the offset: d2/dt2 = -w^2 offset - 2 w rate, w = 1/blend_time,
    with |rate| capped at TRANSITION_SPEED (semi-implicit Euler); below a micrometre it is 0."""
    if float(offset_n @ offset_n + rate_n @ rate_n) < 1e-12:
        return _ZERO, _ZERO
    w = 1.0 / gp.blend_time
    rate = rate_n - dt * (w * w * offset_n + 2.0 * w * rate_n)
    speed = math.sqrt(float(rate @ rate))
    if speed > TRANSITION_SPEED:
        rate = rate * (TRANSITION_SPEED / speed)
    return offset_n + dt * rate, rate


def heading_target(
    gp: GuidanceParams,
    gs: GuidanceState,
    p_n: np.ndarray,
    p_d_n: np.ndarray,
    v_ground_n: np.ndarray,
    p_t_hat_n: np.ndarray,
    site_n: np.ndarray,
) -> float:
    """The heading the current R3 mode asks for (before slewing)."""
    hold = gs.psi_ref
    if gs.heading_mode is HeadingMode.FACE_SITE:
        return _bearing(p_n, site_n, hold)
    if gs.heading_mode is HeadingMode.FACE_DIVER:
        return _bearing(p_n, p_t_hat_n, hold)
    if gs.heading_mode is HeadingMode.ALONG_TRACK:
        moving = math.hypot(v_ground_n[0], v_ground_n[1]) > 0.1
        return math.atan2(v_ground_n[1], v_ground_n[0]) if moving else hold
    # AUTO: along the approach when far from p_d, facing the site near it, blended between
    distance = math.dist(p_n, p_d_n)
    facing = _bearing(p_n, site_n, hold)
    approach = _bearing(p_n, p_d_n, facing)
    w = min(max((distance - gp.near_distance) / gp.near_distance, 0.0), 1.0)
    return wrap_angle(facing + w * wrap_angle(approach - facing))


def _bearing(from_n: np.ndarray, to_n: np.ndarray, fallback: float) -> float:
    dx, dy = to_n[0] - from_n[0], to_n[1] - from_n[1]
    if dx * dx + dy * dy < _MIN_BEARING_DISTANCE**2:
        return fallback
    return math.atan2(dy, dx)


def advance(
    gp: GuidanceParams,
    gs: GuidanceState,
    psi_target: float,
    gamma_dot: float,
    ref: PathReference,
    dt: float,
) -> GuidanceState:
    """Integrate gamma (eq. 36), slew the heading reference, decay the offset."""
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
    )

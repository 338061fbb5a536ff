"""The scalar loop's guidance, compiled (numba): the path reference (11)-(12) and (15), the
path point towards the site and its rate, the target frame's turn rate and the R3 heading
target, written out in floats.

As `sim.control_kernel` is for the control law, this is the scalar loop's only copy:
`sim.guidance`'s functions call these kernels (its module text says what each mode does),
and `guide_stage` is the loop's guide stage in one call. The batch engine (`sim.batch`)
is the other copy, along the runs in numpy; tests/test_batch.py checks that they agree.

The guidance params come as one float array, `GuidanceParams.vector`, indexed by the P_*
names below; a heading mode or an anchor as its index in its enum.
"""

from __future__ import annotations

import math

from sim.guidance import MIN_BEARING_DISTANCE, MIN_COURSE_SPEED
from sim.params import HeadingMode, PathAnchor
from sim.plant_kernel import jit

(P_DIVER_FRAME, P_FRAME_MIN_SPEED, P_FRAME_TIME_S, P_FRAME_RATE_MAX, P_ANCHOR, P_ANCHOR_RAD,
 P_ORBIT_RATE, P_SITE_RATE_RADIUS, P_AXIS_A, P_AXIS_B, P_NEAR_DISTANCE) = range(11)  # fmt: skip
ANCHOR_FIXED, ANCHOR_ORBIT = (tuple(PathAnchor).index(a) for a in (PathAnchor.FIXED,
                                                                    PathAnchor.ORBIT))  # fmt: skip
FACE_SITE, FACE_DIVER, ALONG_TRACK, VELOCITY_THEN_SITE = (
    tuple(HeadingMode).index(m) for m in (HeadingMode.FACE_SITE, HeadingMode.FACE_DIVER,
                                          HeadingMode.ALONG_TRACK, HeadingMode.VELOCITY_THEN_SITE)
)  # fmt: skip
# where path_reference's `out` holds p_d (3), v_ff (3) and dp_d/dgamma (3), all in {N}
P_D, V_FF, DPD_DGAMMA, REFERENCE_SIZE = 0, 3, 6, 9


@jit
def wrap_angle(a):
    """Angle wrapped to [-pi, pi) (sim.frames.wrap_angle: the same floats)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


@jit
def ellipse(a, b, gamma):
    """p_d^t(gamma) = [a cos gamma, b sin gamma, 0] and its derivative in gamma."""
    c, s = math.cos(gamma), math.sin(gamma)
    return (a * c, b * s, 0.0), (-a * s, b * c, 0.0)


@jit
def yaw_rotated(psi, x, y, z):
    """R_z(psi) (x, y, z): R_t of the target frame."""
    c, s = math.cos(psi), math.sin(psi)
    return c * x - s * y, s * x + c * y, z


@jit
def in_target_frame(psi_t, x, y):
    """R_t^T [x, y]: a horizontal vector of {N} in {T}."""
    c, s = math.cos(psi_t), math.sin(psi_t)
    return c * x + s * y, -s * x + c * y


@jit
def ray_angle(a, b, dx, dy, fallback):
    """gamma of the ellipse point on the ray along (dx, dy) in {T}; `fallback` at zero."""
    return math.atan2(a * dy, b * dx) if dx * dx + dy * dy > 1e-12 else fallback


@jit
def frame_rate(gv, psi_t, vx, vy):
    """w_t (about the vertical, rad/s): a diver-turned {T} turns towards the swimming
    direction (v_x, v_y); zero for a north-aligned {T}, and below frame_min_speed."""
    if gv[P_DIVER_FRAME] == 0.0 or math.hypot(vx, vy) <= gv[P_FRAME_MIN_SPEED]:
        return 0.0
    error = wrap_angle(math.atan2(vy, vx) - psi_t)
    limit = gv[P_FRAME_RATE_MAX]
    return min(max(error / gv[P_FRAME_TIME_S], -limit), limit)


@jit
def ray_gamma(site, p_t, v_t, fallback, r_reg, a, b, psi_t, w_t):
    """(gamma_d, gamma_dot_d): the path point on the ray from the diver to a fixed site, and
    its rate for a diver moving at v_t in a frame turning at w_t (sim.guidance.ray_gamma)."""
    dx, dy = in_target_frame(psi_t, site[0] - p_t[0], site[1] - p_t[1])
    vx, vy = in_target_frame(psi_t, v_t[0], v_t[1])
    ddx, ddy = -vx + w_t * dy, -vy - w_t * dx
    bx, ay = b * dx, a * dy
    den = bx * bx + ay * ay + a * b * r_reg * r_reg
    rate = a * b * (dx * ddy - dy * ddx) / den if den > 1e-12 else 0.0
    return ray_angle(a, b, dx, dy, fallback), rate


@jit
def desired_gamma(gv, gamma, psi_t, site, p_t, v_t, w_t):
    """(gamma_d, gamma_dot_d) of the configured anchor; the orbit has no place to settle
    at (gamma_d = gamma) and moves on at orbit_rate."""
    anchor = gv[P_ANCHOR]
    if anchor == ANCHOR_FIXED:
        return gv[P_ANCHOR_RAD], 0.0
    if anchor == ANCHOR_ORBIT:
        return gamma, gv[P_ORBIT_RATE]
    a, b = gv[P_AXIS_A], gv[P_AXIS_B]
    return ray_gamma(site, p_t, v_t, gamma, gv[P_SITE_RATE_RADIUS], a, b, psi_t, w_t)


@jit
def path_reference(gv, follow, gamma, psi_t, goal, offset, offset_rate, site, p_t, v_t, out):
    """The reference of the outer loop in the current position mode: p_d, v_ff and
    dp_d/dgamma into `out` (the layout above); returns (gamma_dot_d, gamma_tilde, w_t).
    HOLD and GO_TO: the goal plus the transition offset, at its rate."""
    if not follow:
        for i in range(3):
            out[P_D + i] = goal[i] + offset[i]
            out[V_FF + i] = offset_rate[i]
            out[DPD_DGAMMA + i] = 0.0
        return 0.0, 0.0, 0.0
    w_t = frame_rate(gv, psi_t, v_t[0], v_t[1])
    gamma_d, gamma_dot_d = desired_gamma(gv, gamma, psi_t, site, p_t, v_t, w_t)
    p_rel, dp_dgamma = ellipse(gv[P_AXIS_A], gv[P_AXIS_B], gamma)
    turn = (0.0, 0.0, 0.0)
    if gv[P_DIVER_FRAME] != 0.0:  # a north-aligned {T}: R_t = I and w_t = 0, nothing to turn
        p_rel, dp_dgamma = yaw_rotated(psi_t, *p_rel), yaw_rotated(psi_t, *dp_dgamma)
        turn = (-w_t * p_rel[1], w_t * p_rel[0], 0.0)  # R_t S(w_t) p_d^t
    for i in range(3):
        out[P_D + i] = p_t[i] + p_rel[i] + offset[i]  # (11)
        out[V_FF + i] = v_t[i] + dp_dgamma[i] * gamma_dot_d + turn[i] + offset_rate[i]  # (12)
        out[DPD_DGAMMA + i] = dp_dgamma[i]
    return gamma_dot_d, wrap_angle(gamma - gamma_d), w_t  # (15a) on the closed path


@jit
def course(vx, vy, fallback):
    """Direction of the velocity over ground; `fallback` below MIN_COURSE_SPEED."""
    if math.hypot(vx, vy) <= MIN_COURSE_SPEED:
        return fallback
    return math.atan2(vy, vx)


@jit
def bearing(from_n, to_n, fallback):
    dx, dy = to_n[0] - from_n[0], to_n[1] - from_n[1]
    if dx * dx + dy * dy < MIN_BEARING_DISTANCE**2:
        return fallback
    return math.atan2(dy, dx)


@jit
def heading_target(gv, mode, psi_ref, p, p_d, v_ground, p_t, site):
    """The heading the R3 mode asks for (before slewing); psi_ref where it is undefined."""
    if mode == FACE_SITE:
        return bearing(p, site, psi_ref)
    if mode == FACE_DIVER:
        return bearing(p, p_t, psi_ref)
    if mode == ALONG_TRACK:
        return course(v_ground[0], v_ground[1], psi_ref)
    # AUTO: towards p_d when far from it, facing the site near it, blended between;
    # VELOCITY_THEN_SITE: along the velocity over ground when far (towards p_d when slow)
    d0, d1, d2 = p[0] - p_d[0], p[1] - p_d[1], p[2] - p_d[2]
    distance = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
    facing = bearing(p, site, psi_ref)
    approach = bearing(p, p_d, facing)
    if mode == VELOCITY_THEN_SITE:
        approach = course(v_ground[0], v_ground[1], approach)
    near = gv[P_NEAR_DISTANCE]
    w = min(max((distance - near) / near, 0.0), 1.0)
    return wrap_angle(facing + w * wrap_angle(approach - facing))


@jit
def guide_stage(gv, follow, heading_mode, gamma, psi_t, psi_ref, goal, offset, offset_rate,
                site, p_t, v_t, p, R, dvl_b, out):  # fmt: skip
    """sim.loop.guide: the path reference into `out` (path_reference), and the R3 heading
    target with the velocity over ground R dvl_b; returns (gamma_dot_d, gamma_tilde, w_t,
    psi_target)."""
    gamma_dot_d, gamma_tilde, w_t = path_reference(
        gv, follow, gamma, psi_t, goal, offset, offset_rate, site, p_t, v_t, out
    )
    v_ground = (
        R[0, 0] * dvl_b[0] + R[0, 1] * dvl_b[1] + R[0, 2] * dvl_b[2],
        R[1, 0] * dvl_b[0] + R[1, 1] * dvl_b[1] + R[1, 2] * dvl_b[2],
        0.0,  # the heading modes use the horizontal velocity only
    )
    psi_target = heading_target(gv, heading_mode, psi_ref, p, out[P_D : P_D + 3], v_ground,
                                p_t, site)  # fmt: skip
    return gamma_dot_d, gamma_tilde, w_t, psi_target

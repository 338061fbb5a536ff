"""Guidance in closed loop: the ellipse, the target frame turning with the diver (a place
held at the diver's right shoulder) and the heading of the paper's Section VI."""

import math

import numpy as np
import pytest

from sim.batch import run_batch
from sim.config import preset, with_changes
from sim.guidance import heading_target, initial_guidance
from sim.params import GuidanceParams, HeadingMode, PathAnchor, PathShape, TargetFrame
from sim.runner import run

PAPER = preset("paper").params
CLEAN_FIX = {"sensors.sigma_xyz": 0.1, "filter.r_diag": [0.01, 0.01, 0.01]}


def window(log, t0, t1):
    t = log.column("t")
    return (t >= t0) & (t <= t1)


def relative(log, who="diver"):
    return log.columns("x", "y", "z") - log.columns(f"{who}_x", f"{who}_y", f"{who}_z")


@pytest.mark.slow
def test_the_auv_holds_the_divers_right_shoulder_through_a_turn():
    """{T} turns with the diver's swimming direction; anchor 90 deg is its right: east of a
    diver swimming north, south of one swimming east (NED), 4 m away."""
    legs = [[80.0, [0.2, 0.0, 0.0]], [80.0, [0.0, 0.2, 0.0]]]
    changes = {"dt": 0.02, "duration": 160.0, "diver.motion": "scripted", "diver.legs": legs,
               "guidance.target_frame": "diver", "guidance.path_anchor": "fixed",
               "gains.k_gamma": 0.2, **CLEAN_FIX}  # fmt: skip
    log = run(with_changes(PAPER, changes))
    rel = relative(log)[:, :2]
    north_leg, east_leg = window(log, 72.0, 80.0), window(log, 125.0, 160.0)
    assert np.linalg.norm(rel[north_leg] - [0.0, 4.0], axis=1).max() < 1.2
    assert np.linalg.norm(rel[east_leg] - [-4.0, 0.0], axis=1).max() < 1.0


@pytest.mark.slow
def test_the_auv_converges_onto_the_ellipse_at_its_point_towards_the_site():
    changes = {"dt": 0.02, "guidance.path_shape": "ellipse", "guidance.ellipse_axes": [7.0, 3.0],
               **CLEAN_FIX}  # fmt: skip
    log = run(with_changes(PAPER, changes))
    late = window(log, 150.0, 200.0)
    rel = relative(log, "diver_hat")[late]
    on_ellipse = np.hypot(rel[:, 0] / 7.0, rel[:, 1] / 3.0)
    assert np.abs(on_ellipse - 1.0).max() < 0.1
    site_point = log.columns("p_d_site_x", "p_d_site_y")[late]
    assert np.linalg.norm(log.columns("x", "y")[late] - site_point, axis=1).max() < 0.5
    site = np.array(PAPER.guidance.site_n[:2])
    towards_site = site - log.columns("diver_hat_x", "diver_hat_y")[late]
    off_ray = np.arctan2(rel[:, 1], rel[:, 0]) - np.arctan2(*towards_site.T[::-1])
    assert np.abs(np.angle(np.exp(1j * off_ray))).max() < math.radians(8)  # towards the site
    assert np.ptp(log.column("range")[late]) > 0.5  # not the circle: the range moves


@pytest.mark.slow
def test_velocity_then_site_heads_along_the_velocity_then_faces_the_site():
    """Section VI: 'while approaching the diver, the AUV must align its heading with the body
    surge axis', Fig. 6: 'the heading aligned with the velocity vector'; near it, the site."""
    changes = {"dt": 0.02, "guidance.heading_mode": "velocity_then_site", **CLEAN_FIX}
    log = run(with_changes(PAPER, changes))
    psi = log.column("psi")
    course = psi + np.arctan2(log.column("v"), log.column("u"))  # body velocity to {N}
    speed = np.hypot(log.column("u"), log.column("v"))
    far = np.linalg.norm(log.columns("x", "y", "z") - log.columns("p_d_x", "p_d_y", "p_d_z"),
                         axis=1) > 2 * PAPER.guidance.near_distance  # fmt: skip
    approach = far & (speed > 0.2) & (log.column("t") > 10.0)  # after the first slew
    assert approach.sum() > 25
    misalignment = np.abs(np.angle(np.exp(1j * (psi - course))))[approach]
    assert np.median(misalignment) < math.radians(20)  # the course is noisy at 0.2 m/s
    late = window(log, 150.0, 200.0)
    site = np.array(PAPER.guidance.site_n[:2]) - log.columns("x", "y")[late]
    facing = np.abs(np.angle(np.exp(1j * (psi[late] - np.arctan2(site[:, 1], site[:, 0])))))
    assert facing.max() < math.radians(10)


def test_far_from_p_d_velocity_then_site_follows_the_course_and_auto_the_bearing():
    gp = GuidanceParams()
    p, p_d, site = np.zeros(3), np.array([20.0, 0.0, 0.0]), np.array([0.0, -30.0, 0.0])
    east = np.array([0.0, 0.3, 0.0])
    gs = initial_guidance(gp, p, 1.0, p_d)

    def target(mode, where_p_d, velocity):
        return heading_target(gp, gs._replace(heading_mode=mode), p, where_p_d, velocity, p_d, site)

    assert math.isclose(target(HeadingMode.VELOCITY_THEN_SITE, p_d, east), math.pi / 2)
    assert math.isclose(target(HeadingMode.AUTO, p_d, east), 0.0)
    slow = 0.2 * east
    assert math.isclose(target(HeadingMode.VELOCITY_THEN_SITE, p_d, slow), 0.0)  # towards p_d
    for mode in (HeadingMode.VELOCITY_THEN_SITE, HeadingMode.AUTO):  # at p_d: face the site
        assert math.isclose(target(mode, p + 0.1, east), -math.pi / 2)


def test_the_diver_right_over_the_site_without_regulariser_is_no_fault():
    """site_rate_radius = 0 with the diver over the site: gamma_dot_d was 0/0 = NaN there and
    the run faulted at its first step; the rate is 0 there (the point is undefined)."""
    over_the_site = {"duration": 1.0, "guidance.site_n": [0.0, 0.0, 1.0],
                     "guidance.site_rate_radius": 0.0, "sensors.sigma_xyz": 0.0,
                     "diver.p0_n": [0.0, 0.0, 0.0], "diver.v0_n": [0.0, 0.0, 0.1],
                     "diver.depth_min": 0.0}  # fmt: skip
    params = with_changes(PAPER, over_the_site)
    (batch,) = run_batch([params])
    assert batch.error is None and np.isfinite(batch.log.rows()).all()
    np.testing.assert_allclose(run(params).rows(), batch.log.rows(), rtol=1e-9, atol=1e-9)


def test_the_kernels_read_each_guidance_param_by_its_own_name():
    """GuidanceParams.vector is in the order of sim.guidance_kernel's P_* names: every
    entry distinct, each name finds its own value (a swapped pair would fail here)."""
    from sim import guidance_kernel as kernel

    gp = GuidanceParams(
        target_frame=TargetFrame.DIVER, frame_min_speed=0.07, frame_time_s=11.0,
        frame_rate_max=0.21, path_anchor=PathAnchor.ORBIT, anchor_deg=45.0, orbit_rate=0.06,
        site_rate_radius=4.5, path_shape=PathShape.ELLIPSE, ellipse_axes=(6.5, 5.5),
        near_distance=2.5,
    )  # fmt: skip
    by_name = {
        "P_DIVER_FRAME": 1.0, "P_FRAME_MIN_SPEED": 0.07, "P_FRAME_TIME_S": 11.0,
        "P_FRAME_RATE_MAX": 0.21, "P_ANCHOR": float(kernel.ANCHOR_ORBIT),
        "P_ANCHOR_RAD": math.radians(45.0), "P_ORBIT_RATE": 0.06, "P_SITE_RATE_RADIUS": 4.5,
        "P_AXIS_A": 6.5, "P_AXIS_B": 5.5, "P_NEAR_DISTANCE": 2.5,
    }  # fmt: skip
    assert len(gp.vector) == len(by_name)
    assert {name: float(gp.vector[getattr(kernel, name)]) for name in by_name} == by_name

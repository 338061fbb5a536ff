"""The diver's localisation means of the paper's Section IV-D beside the USBL.

Each sensor turns the truth at its measurement time into a `FixEvent` (sim.sensors): when
the vehicle knows it (t_arrival, after the acoustic or processing delay), the position fix
it shows (z_n, or None) and the tracker's `Measurement` (None when nothing was measured).
Figures and their sources: docs/sensors.md.

- LBL: the diver's interrogator ranges the seabed transponders at surveyed positions and
  reads its depth gauge; the fix is the least-squares multilateration of the replies that
  came back (at least three), with its covariance from the geometry (J^T W J)^-1, relayed
  to the AUV by acoustic modem. Known after the slowest two-way reply, the relay's travel
  time and the modem packet.
- Range-only: the AUV's modem measures the two-way travel time to the diver's modem; the
  tracker updates on the range, h(x) = |p_t - p_auv| (an extended Kalman update), and on
  the diver's depth if its reply carries the depth gauge's reading (`send_depth`; on a
  level orbit the range alone cannot tell the depth, nor its sign). Only the range
  direction is observed at each range: the horizontal position is observable only if the
  AUV moves round the diver (path_anchor "orbit", the paper's Fig. 3).
- Visual: a forward camera with a field of view, a range limit set by turbidity and a
  probability of detection; a detection gives the diver's bearing (azimuth, elevation) and
  a coarse range from its apparent size, turned into a fix with the covariance of that
  spherical measurement.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sim import streams
from sim.params import CameraParams, LblParams, Localisation, RangeOnlyParams, SensorParams
from sim.sensors import FixEvent, ping
from sim.streams import Source
from sim.tracking import Measurement, PositionFix

_GAUSS_NEWTON_STEPS = 8
SOURCES = {
    Localisation.USBL: Source.USBL,
    Localisation.LBL: Source.LBL,
    Localisation.RANGE_ONLY: Source.RANGE,
    Localisation.VISUAL: Source.CAMERA,
}


@dataclass(frozen=True, slots=True)
class RangeFrom(Measurement):
    """The diver's range from a known point (the AUV's modem at the measurement time),
    with the diver's depth if the packet carries it: h(x) = |p_t - anchor| [, p_z],
    H = [u^T 0] [; e_z^T 0] with u the unit vector from the anchor."""

    anchor_n: np.ndarray

    def predict(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        d = x[:3] - self.anchor_n
        r = max(math.sqrt(float(d @ d)), 1e-6)
        H = np.zeros((self.z.size, 6))
        H[0, :3] = d / r
        if self.z.size == 1:
            return np.array([r]), H
        H[1, 2] = 1.0
        return np.array([r, x[2]]), H


def period(sp: SensorParams) -> float:
    """Seconds between two measurements of the selected localisation."""
    match sp.localisation:  # read every step: not a dict of every choice built each time
        case Localisation.USBL:
            return sp.period_s
        case Localisation.LBL:
            return sp.lbl.period_s
        case Localisation.RANGE_ONLY:
            return sp.range_only.period_s
        case Localisation.VISUAL:
            return sp.camera.period_s
    raise ValueError(f"unknown localisation {sp.localisation!r}")


def measure(
    sp: SensorParams,
    seed: int,
    n: int,
    t: float,
    p_auv_n: np.ndarray,
    R_nb: np.ndarray,
    p_diver_n: np.ndarray,
) -> FixEvent:
    """Measurement n (draw n of the sensor's stream) taken at time t."""
    draw = streams.draw(seed, SOURCES[sp.localisation], n)
    if sp.localisation is Localisation.LBL:
        return lbl_cycle(sp.lbl, sp.sound_speed, t, p_auv_n, p_diver_n, draw)
    if sp.localisation is Localisation.RANGE_ONLY:
        return modem_range(sp.range_only, sp.sound_speed, t, p_auv_n, p_diver_n, draw)
    if sp.localisation is Localisation.VISUAL:
        return camera_frame(sp.camera, t, p_auv_n, R_nb, p_diver_n, draw)
    return ping(sp, t, p_auv_n, R_nb, p_diver_n, draw)


def lbl_cycle(lp: LblParams, c: float, t: float, p_auv_n, p_diver_n, draw: np.ndarray) -> FixEvent:
    """One interrogation: replies lost by dropout or beyond reach; a fix from >= 3."""
    beacons = np.asarray(lp.beacons_n, float)
    k = len(beacons)
    ranges = np.linalg.norm(beacons - p_diver_n, axis=1)
    replied = (draw[9 : 9 + k] >= lp.dropout_prob) & (ranges <= lp.max_range_m)
    measured = ranges + lp.sigma_range_m * draw[:k]
    depth = p_diver_n[2] + lp.sigma_depth_m * draw[8]
    relay = math.dist(p_auv_n, p_diver_n) / c + lp.relay_s
    t_arrival = t + 2.0 * float(ranges.max()) / c + relay
    if replied.sum() < 3:
        return FixEvent(t_meas=t, t_arrival=t_arrival, z_n=None)
    try:
        z, R = multilaterate(beacons[replied], measured[replied], lp.sigma_range_m, depth,
                             lp.sigma_depth_m)  # fmt: skip
    except np.linalg.LinAlgError:  # the replies that came back stand on one line
        return FixEvent(t_meas=t, t_arrival=t_arrival, z_n=None)
    return FixEvent(t_meas=t, t_arrival=t_arrival, z_n=z, measurement=PositionFix(z=z, R=R))


def multilaterate(
    beacons: np.ndarray, ranges: np.ndarray, sigma_r: float, depth: float, sigma_depth: float
) -> tuple[np.ndarray, np.ndarray]:
    """Weighted least squares of |p - b_i| = r_i and p_z = depth by Gauss-Newton, from the
    beacons' centroid at the measured depth; (p, (J^T W J)^-1) at the solution."""
    p = np.array([*beacons[:, :2].mean(axis=0), depth])
    w = np.concatenate((np.full(len(ranges), sigma_r**-2), [sigma_depth**-2]))
    for _ in range(_GAUSS_NEWTON_STEPS):
        d = p - beacons
        r = np.maximum(np.linalg.norm(d, axis=1), 1e-9)
        J = np.vstack((d / r[:, None], [0.0, 0.0, 1.0]))
        f = np.concatenate((r - ranges, [p[2] - depth]))
        information = J.T @ (w[:, None] * J)
        p = p - np.linalg.solve(information, J.T @ (w * f))
    return p, np.linalg.inv(information)


def modem_range(
    rp: RangeOnlyParams, c: float, t: float, p_auv_n, p_diver_n, draw: np.ndarray
) -> FixEvent:
    """A two-way travel-time range, known after 2 r / c; with the diver's depth gauge
    reading in the reply packet if send_depth. The tracker's R assumes filter_sigma_m for
    the range: a range is linear in the position only to first order, and with a position
    uncertainty sigma_p across the line of sight at range r the neglected term is about
    sigma_p^2 / (2 r) (0.25 m for 1.4 m at 4 m), which an EKF that trusts sigma_m alone
    does not know about; it then diverges when the AUV orbits its own estimate."""
    r = math.dist(p_auv_n, p_diver_n)
    t_arrival = t + 2.0 * r / c
    if draw[2] < rp.dropout_prob or r > rp.max_range_m:
        return FixEvent(t_meas=t, t_arrival=t_arrival, z_n=None)
    z = [r + rp.sigma_m * draw[0]]
    variances = [rp.filter_sigma_m**2]
    if rp.send_depth:
        z.append(p_diver_n[2] + rp.sigma_depth_m * draw[1])
        variances.append(rp.sigma_depth_m**2)
    m = RangeFrom(z=np.array(z), R=np.diag(variances), anchor_n=np.array(p_auv_n, float))
    return FixEvent(t_meas=t, t_arrival=t_arrival, z_n=None, measurement=m)


def in_view(cp: CameraParams, d_b: np.ndarray) -> bool:
    """The diver (at d_b in {B}) inside the frustum: ahead, within the field of view and
    the visibility."""
    azimuth = math.atan2(d_b[1], d_b[0])
    elevation = math.atan2(d_b[2], math.hypot(d_b[0], d_b[1]))
    half_h, half_v = (math.radians(a) / 2.0 for a in cp.fov_deg)
    r = math.sqrt(float(d_b @ d_b))
    return (
        d_b[0] > 0.0
        and abs(azimuth) <= half_h
        and abs(elevation) <= half_v
        and (r <= cp.visibility_m)
    )


def camera_frame(
    cp: CameraParams, t: float, p_auv_n, R_nb: np.ndarray, p_diver_n, draw: np.ndarray
) -> FixEvent:
    """A detector frame: a detection (probability p_detect) only when the diver is in view;
    bearing noise sigma_bearing, range noise sigma_range_frac of the range."""
    d_b = R_nb.T @ (p_diver_n - p_auv_n)
    t_arrival = t + cp.latency_s
    if not in_view(cp, d_b) or draw[3] >= cp.p_detect:
        return FixEvent(t_meas=t, t_arrival=t_arrival, z_n=None)
    sigma_b = math.radians(cp.sigma_bearing_deg)
    r = math.sqrt(float(d_b @ d_b)) * (1.0 + cp.sigma_range_frac * draw[2])
    az = math.atan2(d_b[1], d_b[0]) + sigma_b * draw[0]
    el = math.atan2(d_b[2], math.hypot(d_b[0], d_b[1])) + sigma_b * draw[1]
    ca, sa, ce, se = math.cos(az), math.sin(az), math.cos(el), math.sin(el)
    unit = np.array([ce * ca, ce * sa, se])
    J = np.column_stack((unit, r * np.array([-ce * sa, ce * ca, 0.0]),
                         r * np.array([-se * ca, -se * sa, ce])))  # fmt: skip
    J = R_nb @ J  # d p_n / d (r, az, el)
    spread = np.diag([(cp.sigma_range_frac * r) ** 2, sigma_b**2, sigma_b**2])
    z = np.asarray(p_auv_n, float) + R_nb @ (r * unit)
    R = J @ spread @ J.T + 1e-6 * np.eye(3)  # a floor: the bearing-only directions at 0 noise
    return FixEvent(t_meas=t, t_arrival=t_arrival, z_n=z, measurement=PositionFix(z=z, R=R))

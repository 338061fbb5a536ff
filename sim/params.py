"""Frozen parameter types of the simulation, with their units and bounds.

These dataclasses are what `sim.loop.step` reads. Each field carries its unit and allowed
range as pydantic metadata, so `sim.config` validates scenario files, CLI flags and browser
values against this one source (plain construction in code does not validate).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from enum import StrEnum
from functools import cached_property
from typing import Annotated

import numpy as np
from pydantic import ConfigDict, Field

from sim.streams import Source, generator


def _params(cls):
    """A frozen dataclass that rejects unknown fields when pydantic validates it, and turns
    plain strings given for its enum fields into the enum, so `is` comparisons hold."""
    cls.__pydantic_config__ = ConfigDict(extra="forbid")
    enums = {
        name: type(value)
        for name, value in vars(cls).items()
        if name in vars(cls).get("__annotations__", {}) and isinstance(value, StrEnum)
    }
    if enums:
        cls.__post_init__ = _coercing_enums(enums, vars(cls).get("__post_init__"))
    return dataclass(frozen=True)(cls)


def _coercing_enums(enums: dict[str, type[StrEnum]], post_init):
    """A __post_init__ that coerces the fields in `enums`, then runs `post_init` (if any)."""

    def post_init_with_enums(self):
        for name, enum in enums.items():
            object.__setattr__(self, name, enum(getattr(self, name)))
        if post_init is not None:
            post_init(self)

    return post_init_with_enums


def _in(lo: float, hi: float, doc: str) -> Field:
    """Field metadata: a closed range [lo, hi] and a description that gives the unit."""
    return Field(ge=lo, le=hi, description=doc, allow_inf_nan=False)


Coord = Annotated[float, _in(-1e4, 1e4, "m")]
Vec3 = tuple[Coord, Coord, Coord]
Speed = Annotated[float, _in(-3.0, 3.0, "m/s")]
Velocity3 = tuple[Speed, Speed, Speed]
Coef = Annotated[float, _in(0.0, 1e4, "SI units of the coefficient")]
Coef3 = tuple[Coef, Coef, Coef]
Coef6 = tuple[Coef, Coef, Coef, Coef, Coef, Coef]
Offset = Annotated[float, _in(-1.0, 1.0, "m, in {B}")]


def _frozen(a) -> np.ndarray:
    out = np.array(a, dtype=float)
    out.setflags(write=False)
    return out


@dataclass(frozen=True)
class PlantCoefficients:
    """The plant's coefficients as plain floats (`sim.vehicle.model_forces`) and as arrays
    (`columns`, for the compiled RK4 step)."""

    m: tuple[float, ...]
    m_inv: tuple[float, ...]
    d_lin: tuple[float, ...]
    d_quad: tuple[float, ...]
    net_weight: float  # W - B, N
    moment_arm: tuple[float, float, float]  # W r_g - B r_b, N m

    @staticmethod
    def of(vp: VehicleParams) -> PlantCoefficients:
        return PlantCoefficients(
            m=tuple(vp.m_diag.tolist()),
            m_inv=tuple(vp.m_inv.tolist()),
            d_lin=tuple(float(d) for d in vp.d_lin),
            d_quad=tuple(float(d) for d in vp.d_quad),
            net_weight=vp.weight - vp.buoyancy,
            moment_arm=tuple(vp.restoring_arm.tolist()),
        )

    @cached_property
    def columns(self) -> tuple[np.ndarray, ...]:
        """(m, m_inv, d_lin, d_quad, net, arm): this plant as the compiled RK4 step
        (sim.plant_kernel) takes a batch of one, (n, 1) columns and net (1,)."""
        vectors = (self.m, self.m_inv, self.d_lin, self.d_quad)
        return (
            *(np.array(v, dtype=float).reshape(-1, 1) for v in vectors),
            np.array([self.net_weight]),
            np.array(self.moment_arm, dtype=float).reshape(3, 1),
        )


@_params
class VehicleParams:
    """Fossen 6-DOF model coefficients (positive entries of M_A and D) and thruster layout.

    {B} has its origin at the centre of gravity (r_g = 0), so M_RB is diagonal.

    Defaults: BlueROV2 Heavy, von Benzon et al., J. Mar. Sci. Eng. 10(12):1898, 2022,
    Table A1; thruster geometry and T200 limits from the ISR/DSOR bluerov_heavy config
    (shared/design/MODEL.md).
    """

    mass: Annotated[float, _in(1.0, 1000.0, "kg")] = 13.5
    volume: Annotated[float, _in(1e-4, 1.0, "m^3 displaced")] = 0.0134
    rho: Annotated[float, _in(990.0, 1050.0, "kg/m^3 water density")] = 1025.0
    gravity: Annotated[float, _in(9.7, 9.9, "m/s^2 (9.82 in the source paper)")] = 9.82
    r_b: tuple[Offset, Offset, Offset] = (0.0, 0.0, -0.01)  # centre of buoyancy in {B}
    inertia: Coef3 = (0.26, 0.23, 0.37)  # kg m^2, Ix, Iy, Iz
    added_mass: Coef6 = (6.36, 7.12, 18.68, 0.189, 0.135, 0.222)  # kg, kg m^2
    d_lin: Coef6 = (13.7, 0.0, 33.0, 0.0, 0.8, 0.0)  # N s/m, N m s
    d_quad: Coef6 = (141.0, 217.0, 190.0, 1.19, 0.47, 1.50)  # N s^2/m^2, N m s^2
    thruster_max_n: Annotated[float, _in(1.0, 500.0, "N, forward thrust limit")] = 28.8
    thruster_min_n: Annotated[float, _in(-500.0, -1.0, "N, reverse thrust limit")] = -24.9

    @cached_property
    def weight(self) -> float:
        return self.mass * self.gravity  # W = m g

    @cached_property
    def buoyancy(self) -> float:
        return self.rho * self.gravity * self.volume  # B = rho g V

    @cached_property
    def plant(self) -> PlantCoefficients:
        return PlantCoefficients.of(self)

    @cached_property
    def restoring_arm(self) -> np.ndarray:
        """W r_g - B r_b with r_g = 0, N m: the restoring moment is this arm x (R^T e_z)."""
        return _frozen(-self.buoyancy * np.asarray(self.r_b))

    @cached_property
    def m_diag(self) -> np.ndarray:
        """Diagonal of M = M_RB + M_A (r_g = 0 makes M_RB diagonal)."""
        rb = (self.mass, self.mass, self.mass, *self.inertia)
        return _frozen(np.add(rb, self.added_mass))

    @cached_property
    def m_inv(self) -> np.ndarray:
        return _frozen(1.0 / self.m_diag)

    @cached_property
    def d_lin_array(self) -> np.ndarray:
        return _frozen(self.d_lin)

    @cached_property
    def d_quad_array(self) -> np.ndarray:
        return _frozen(self.d_quad)

    @cached_property
    def thruster_positions(self) -> np.ndarray:
        """(8, 3) thruster positions in {B}, m: 4 horizontal then 4 vertical."""
        return _frozen(
            [
                [0.1355, -0.1, 0.0725],
                [0.1355, 0.1, 0.0725],
                [-0.1475, -0.1, 0.0725],
                [-0.1475, 0.1, 0.0725],
                [0.12, -0.22, 0.005],
                [0.12, 0.22, 0.005],
                [-0.12, -0.22, 0.005],
                [-0.12, 0.22, 0.005],
            ]
        )

    @cached_property
    def thruster_directions(self) -> np.ndarray:
        """(8, 3) unit thrust directions in {B}: vectored horizontals at 45 deg, vertical
        heave. This layout gives the per-axis wrench limits of MODEL.md (N about 17 N m)."""
        c = 1.0 / np.sqrt(2.0)
        return _frozen(
            [
                [c, c, 0.0],
                [c, -c, 0.0],
                [c, -c, 0.0],
                [c, c, 0.0],
                [0.0, 0.0, -1.0],
                [0.0, 0.0, -1.0],
                [0.0, 0.0, -1.0],
                [0.0, 0.0, -1.0],
            ]
        )

    @cached_property
    def allocation(self) -> np.ndarray:
        """(6, 8) B with tau = B f: force d_i and moment r_i x d_i per thruster."""
        d = self.thruster_directions
        return _frozen(np.vstack([d.T, np.cross(self.thruster_positions, d).T]))

    @cached_property
    def allocation_pinv(self) -> np.ndarray:
        return _frozen(np.linalg.pinv(self.allocation))

    def perturbed(self, error: float, rng: np.random.Generator) -> VehicleParams:
        """Nominal model for the controller: each inertia, added-mass and damping coefficient
        scaled by (1 +- error), the sign drawn at random.

        The net buoyancy B - W is scaled the same way (the volume absorbs it) rather than
        W and B separately: a trimmed vehicle knows its net buoyancy (2 N here) far better
        than 10 % of its 134 N buoyancy.
        """

        def scale(values):
            values = np.atleast_1d(np.asarray(values, dtype=float))
            signs = rng.choice((-1.0, 1.0), size=values.shape)
            return tuple(float(v) for v in values * (1.0 + error * signs))

        mass = scale(self.mass)[0]
        net_buoyancy = scale(self.buoyancy - self.weight)[0]
        volume = (mass * self.gravity + net_buoyancy) / (self.rho * self.gravity)
        return replace(
            self,
            mass=mass,
            volume=volume,
            inertia=scale(self.inertia),
            added_mass=scale(self.added_mass),
            d_lin=scale(self.d_lin),
            d_quad=scale(self.d_quad),
        )


Qqt = Annotated[float, _in(0.1, 10.0, "diag entry of Q Q^T")]
Limit = Annotated[float, _in(0.05, 3.0, "m/s, speed limit of v_d")]


@_params
class Gains:
    """Controller and observer gains (the paper gives none; see README, "Tuning")."""

    lambda_p: Annotated[float, _in(0.05, 2.0, "m/s, bound of the feedback velocity (16)")] = 0.5
    k_p: Annotated[float, _in(0.01, 5.0, "1/s, position gain (16)")] = 0.25
    k_gamma: Annotated[float, _in(0.001, 10.0, "path-parameter gain (17)")] = 0.05
    rho_gamma: Annotated[float, _in(0.001, 5.0, "bound of the gamma correction (17)")] = 2.0
    k_gamma_tilde: Annotated[float, _in(0.01, 10.0, "1/rad, (17)")] = 2.0
    qqt: tuple[Qqt, Qqt, Qqt] = (1.0, 1.5, 2.0)  # distinct values: Assumption 1
    k_omega: Annotated[float, _in(0.01, 5.0, "1/s, K_omega = k_omega I (25)")] = 1.0
    kd_bandwidth: Annotated[float, _in(0.1, 20.0, "1/s, K_d = kd_bandwidth M_nominal (29)")] = 4.0
    use_accel_feedforward: bool = False  # the M nu_d_dot term of (29); (33) omits it
    observer_l1: Annotated[float, _in(0.01, 20.0, "1/s, observer velocity gain")] = 2.0
    observer_l2: Annotated[float, _in(0.0, 5.0, "1/s, observer current gain")] = 0.1
    speed_limits: tuple[Limit, Limit, Limit] = (0.7, 0.5, 0.7)  # m/s surge, sway, heave (DSOR)
    accel_filter_s: Annotated[float, _in(0.01, 10.0, "s, low-pass of nu_d_dot for (29)")] = 0.5

    def __post_init__(self):
        if len(set(self.qqt)) < 3:
            raise ValueError(f"qqt = {self.qqt}: the values must be distinct (Assumption 1)")

    @cached_property
    def qqt_matrix(self) -> np.ndarray:
        return _frozen(np.diag(self.qqt))

    @cached_property
    def vector(self) -> np.ndarray:
        """The controller's and observer's gains as one array, as the compiled control stage
        takes them (`sim.control_kernel`, whose G_* constants name its entries)."""
        return _frozen(
            (
                self.lambda_p,
                self.k_p,
                self.k_gamma,
                self.rho_gamma,
                self.k_gamma_tilde,
                *self.qqt,
                self.k_omega,
                self.kd_bandwidth,
                *self.speed_limits,
                float(self.use_accel_feedforward),
                self.accel_filter_s,
                self.observer_l1,
                self.observer_l2,
            )
        )


class PositionMode(StrEnum):
    """R1 and R2 of the cooperation architecture (paper, Section III-A)."""

    FOLLOW = "follow"  # R1: moving path following on the circle around the diver
    HOLD = "hold"  # R2: station-keep where the vehicle was when commanded
    GO_TO = "go_to"  # R2: position at a given point (the mission site by default)


class HeadingMode(StrEnum):
    """R3: orientation independent of position."""

    AUTO = "auto"  # paper Section VI: along the motion while approaching, then face the site
    FACE_SITE = "face_site"
    FACE_DIVER = "face_diver"
    ALONG_TRACK = "along_track"
    VELOCITY_THEN_SITE = "velocity_then_site"  # Section VI literally: along the velocity


class PathShape(StrEnum):
    """The path p_d^t(gamma) in the target frame (paper Section VI: circles or ellipses)."""

    CIRCLE = "circle"  # radius r_safe
    ELLIPSE = "ellipse"  # semi-axes ellipse_axes along {T}'s x and y


class TargetFrame(StrEnum):
    """R_t of (11)-(12): how the target frame {T} is oriented."""

    NORTH = "north"  # R_t = I, w_t = 0 (the diver has no attitude of its own)
    DIVER = "diver"  # x along the diver's estimated swimming direction, turning at w_t


class PathAnchor(StrEnum):
    """Which path point gamma_d the AUV settles at."""

    SITE = "site"  # the point towards the mission site (paper Section VI)
    FIXED = "fixed"  # a fixed angle anchor_deg in {T} (90 deg: the diver's right)
    ORBIT = "orbit"  # round and round at orbit_rate (range-only localisation, Fig. 3)


@_params
class GuidanceParams:
    r_safe: Annotated[float, _in(1.0, 20.0, "m, radius of the circle around the diver")] = 4.0
    site_n: Vec3 = (30.0, 10.0, 20.0)  # m, mission site p_m in {N}
    position_mode: PositionMode = PositionMode.FOLLOW  # at start
    heading_mode: HeadingMode = HeadingMode.AUTO  # at start
    near_distance: Annotated[float, _in(0.1, 20.0, "m, AUTO faces the site below")] = 2.0
    site_rate_radius: Annotated[float, _in(0.0, 50.0, "m, regularises gamma_dot_d")] = 4.0
    blend_time: Annotated[float, _in(0.1, 60.0, "s, bumpless mode transition")] = 4.0
    heading_rate_max: Annotated[float, _in(0.01, 2.0, "rad/s, heading slew")] = 0.3
    path_shape: PathShape = PathShape.CIRCLE
    ellipse_axes: tuple[
        Annotated[float, _in(1.0, 50.0, "m, semi-axis along {T} x")],
        Annotated[float, _in(1.0, 50.0, "m, semi-axis along {T} y")],
    ] = (6.0, 4.0)
    target_frame: TargetFrame = TargetFrame.NORTH
    frame_time_s: Annotated[float, _in(0.1, 120.0, "s, {T} turns to the swimming direction")] = 10.0
    frame_rate_max: Annotated[float, _in(0.01, 2.0, "rad/s, the most {T} turns")] = 0.2
    frame_min_speed: Annotated[float, _in(0.0, 1.0, "m/s, {T} holds below this speed")] = 0.05
    path_anchor: PathAnchor = PathAnchor.SITE
    anchor_deg: Annotated[float, _in(-360.0, 360.0, "deg, gamma_d of the fixed anchor")] = 90.0
    orbit_rate: Annotated[float, _in(-1.0, 1.0, "rad/s, gamma_dot_d of the orbit anchor")] = 0.05
    alarm_close_margin: Annotated[float, _in(0.0, 10.0, "m, too close below r_safe - it")] = 1.0
    alarm_far_m: Annotated[float, _in(1.0, 500.0, "m, too far beyond it")] = 15.0
    alarm_contact_lost_s: Annotated[float, _in(0.5, 600.0, "s without an accepted fix")] = 5.0

    @cached_property
    def axes(self) -> tuple[float, float]:
        """Semi-axes (a, b) of the path along {T}'s x and y (a = b = r_safe for the circle)."""
        if self.path_shape is PathShape.ELLIPSE:
            return tuple(self.ellipse_axes)
        return self.r_safe, self.r_safe

    @cached_property
    def vector(self) -> np.ndarray:
        """What the compiled guidance (`sim.guidance_kernel`, whose P_* constants name the
        entries) takes of these params, as one array; the anchor as its index in PathAnchor."""
        return _frozen(
            (
                float(self.target_frame is TargetFrame.DIVER),
                self.frame_min_speed,
                self.frame_time_s,
                self.frame_rate_max,
                tuple(PathAnchor).index(self.path_anchor),
                math.radians(self.anchor_deg),
                self.orbit_rate,
                self.site_rate_radius,
                *self.axes,
                self.near_distance,
            )
        )

    def __post_init__(self):
        closest = self.r_safe - self.alarm_close_margin
        if self.path_shape is PathShape.ELLIPSE and min(self.ellipse_axes) < closest:
            raise ValueError(
                f"ellipse_axes = {tuple(self.ellipse_axes)}: the ellipse passes closer to the"
                f" diver than r_safe - alarm_close_margin = {closest:g} m; each semi-axis must"
                " be at least that"
            )


class UsblModel(StrEnum):
    PAPER = "paper"  # i.i.d. Gaussian per axis every Ts (Section VI)
    REALISTIC = "realistic"  # range/bearing/elevation noise, blind cone, dropouts, delay


class Localisation(StrEnum):
    """How the AUV locates the diver (paper Section IV-D; docs/sensors.md)."""

    USBL = "usbl"  # the AUV's USBL: position fixes (sensors.usbl_model)
    LBL = "lbl"  # seabed transponders ranged by the diver's unit, relayed to the AUV
    RANGE_ONLY = "range_only"  # the AUV modem's range to the diver, nothing else
    VISUAL = "visual"  # the AUV's camera: bearing and a coarse range when in view


MAX_BEACONS = 8
BeaconCoord = Annotated[float, _in(-1e4, 1e4, "m, surveyed transponder coordinate in {N}")]


@_params
class LblParams:
    """Long baseline: seabed transponders at surveyed positions, ranged by the diver's
    interrogator every period_s, with the diver's depth gauge; the fix by multilateration,
    relayed to the AUV by acoustic modem (docs/sensors.md)."""

    beacons_n: tuple[tuple[BeaconCoord, BeaconCoord, BeaconCoord], ...] = (
        (-20.0, -20.0, 40.0),
        (50.0, -20.0, 40.0),
        (50.0, 50.0, 40.0),
        (-20.0, 50.0, 40.0),
    )
    period_s: Annotated[float, _in(0.2, 30.0, "s, interrogation cycle")] = 1.0
    sigma_range_m: Annotated[float, _in(0.001, 10.0, "m, range noise per transponder")] = 0.05
    sigma_depth_m: Annotated[float, _in(0.001, 5.0, "m, the diver's depth gauge")] = 0.1
    dropout_prob: Annotated[float, _in(0.0, 1.0, "probability a reply is lost")] = 0.05
    max_range_m: Annotated[float, _in(1.0, 1e4, "m, transponder reach")] = 1000.0
    relay_s: Annotated[float, _in(0.0, 10.0, "s, modem packet to the AUV")] = 0.5

    def __post_init__(self):
        if not 3 <= len(self.beacons_n) <= MAX_BEACONS:
            raise ValueError(
                f"lbl.beacons_n has {len(self.beacons_n)} transponders: 3 to {MAX_BEACONS}"
            )
        horizontal = np.array(self.beacons_n, float)[:, :2]
        spread = np.linalg.svd(horizontal - horizontal.mean(axis=0), compute_uv=False)
        if spread[1] < 1.0:  # m: the transponders must not stand on one line
            raise ValueError(
                "lbl.beacons_n: the transponders lie on one line (or one point); "
                "multilateration needs them spread over the horizontal plane"
            )


@_params
class RangeOnlyParams:
    """Single-beacon range: the AUV's modem measures the two-way travel time to the diver's."""

    period_s: Annotated[float, _in(0.2, 30.0, "s, between two ranges")] = 2.0
    sigma_m: Annotated[float, _in(0.001, 10.0, "m, range noise")] = 0.1
    dropout_prob: Annotated[float, _in(0.0, 1.0, "probability a range is lost")] = 0.1
    max_range_m: Annotated[float, _in(1.0, 1e4, "m, modem reach")] = 1000.0
    send_depth: bool = True  # the reply carries the diver's depth gauge reading
    filter_sigma_m: Annotated[
        float, _in(0.001, 10.0, "m, range noise the tracker assumes (R of the range)")
    ] = 0.5  # above sigma_m: the extended update's linearisation error, docs/sensors.md
    sigma_depth_m: Annotated[float, _in(0.001, 5.0, "m, the diver's depth gauge")] = 0.1
    poor_geometry_m: Annotated[float, _in(0.1, 100.0, "m, estimate std flagged poor")] = 1.5


@_params
class CameraParams:
    """A forward camera on the AUV and a diver detector (docs/sensors.md)."""

    fov_deg: tuple[
        Annotated[float, _in(1.0, 179.0, "deg, horizontal field of view")],
        Annotated[float, _in(1.0, 179.0, "deg, vertical field of view")],
    ] = (80.0, 64.0)
    visibility_m: Annotated[float, _in(0.5, 50.0, "m, detection range set by turbidity")] = 8.0
    period_s: Annotated[float, _in(0.05, 10.0, "s, between detector frames")] = 0.2
    p_detect: Annotated[float, _in(0.0, 1.0, "probability of detection in view")] = 0.8
    sigma_bearing_deg: Annotated[float, _in(0.0, 20.0, "deg, azimuth/elevation noise")] = 1.0
    sigma_range_frac: Annotated[float, _in(0.01, 1.0, "range noise per m (size cue)")] = 0.15
    latency_s: Annotated[float, _in(0.0, 5.0, "s, image to detection")] = 0.15


@_params
class SensorParams:
    """USBL fixes of the diver and the DVL bottom-lock velocity (MODEL.md, USBL), or the
    other localisation means of Section IV-D (`localisation`)."""

    localisation: Localisation = Localisation.USBL
    usbl_model: UsblModel = UsblModel.PAPER
    period_s: Annotated[float, _in(0.1, 10.0, "s, Ts between fixes")] = 1.0
    sigma_xyz: Annotated[float, _in(0.0, 10.0, "m, paper model noise per axis")] = 0.4
    sigma_range_m: Annotated[float, _in(0.0, 5.0, "m, realistic range noise floor")] = 0.05
    sigma_range_frac: Annotated[float, _in(0.0, 0.1, "range noise per m of range")] = 0.001
    sigma_angle_deg: Annotated[float, _in(0.0, 20.0, "deg, bearing/elevation noise")] = 1.0
    horizontal_inflation: Annotated[float, _in(1.0, 10.0, "angle noise x at horizon")] = 3.0
    blind_cone_deg: Annotated[float, _in(0.0, 90.0, "deg, half-angle above the array")] = 30.0
    dropout_prob: Annotated[float, _in(0.0, 1.0, "probability a fix is lost")] = 0.05
    max_range_m: Annotated[float, _in(1.0, 5000.0, "m")] = 500.0
    sound_speed: Annotated[float, _in(1400.0, 1600.0, "m/s")] = 1500.0
    dvl_sigma: Annotated[float, _in(0.0, 0.5, "m/s, DVL velocity noise")] = 0.0
    lbl: LblParams = field(default_factory=LblParams)
    range_only: RangeOnlyParams = field(default_factory=RangeOnlyParams)
    camera: CameraParams = field(default_factory=CameraParams)


class TrackerKind(StrEnum):
    CV = "cv"  # the paper's constant-velocity Kalman filter, eq. (1)-(8)
    IMM = "imm"  # near-constant-velocity and manoeuvre models, filterpy IMMEstimator
    ADAPTIVE = "adaptive"  # CV with R estimated from the innovations over a window


@_params
class FilterParams:
    sigma_q: Annotated[float, _in(1e-4, 10.0, "m/s^2, acceleration std (7)")] = 0.1
    r_diag: tuple[
        Annotated[float, _in(1e-4, 100.0, "m^2")],
        Annotated[float, _in(1e-4, 100.0, "m^2")],
        Annotated[float, _in(1e-4, 100.0, "m^2")],
    ] = (0.1, 0.1, 0.1)  # eq. (8): variances on the diagonal
    gate_chi2: Annotated[float, _in(1.0, 1e6, "Mahalanobis^2 gate")] = 16.27  # chi2(3) 99.9 %
    p0_pos: Annotated[float, _in(1e-4, 1e4, "m^2 initial position variance")] = 1.0
    p0_vel: Annotated[float, _in(1e-4, 100.0, "(m/s)^2 initial velocity variance")] = 0.25
    sample_s: Annotated[float, _in(0.0, 10.0, "s, T_s of (3) and (7); 0: the control step")] = 0.0
    predict_per_fix: bool = False  # the older reading: one prediction per fix, T_s = its interval
    reacquire_fixes: Annotated[
        int, Field(ge=0, le=20, description="gated fixes in a consistent run that re-initialise")
    ] = 3  # 0: never; else at least 3 (a run of 3 is what tests constant velocity)
    kind: TrackerKind = TrackerKind.CV
    match_sensor: bool = False  # R from the USBL model's own noise instead of r_diag
    manoeuvre_sigma_q: Annotated[float, _in(1e-3, 10.0, "m/s^2, IMM manoeuvre model")] = 0.5
    switch_prob: Annotated[float, _in(1e-4, 0.5, "IMM mode switch probability per fix")] = 0.05
    adaptive_window: Annotated[int, Field(ge=3, le=500, description="fixes in R's window")] = 20
    adaptive_r_min: Annotated[float, _in(1e-4, 100.0, "m^2, lower bound of adaptive R")] = 0.01
    adaptive_r_max: Annotated[float, _in(1e-4, 100.0, "m^2, upper bound of adaptive R")] = 16.0

    def __post_init__(self):
        if self.adaptive_r_min > self.adaptive_r_max:
            raise ValueError(
                f"adaptive_r_min ({self.adaptive_r_min}) exceeds adaptive_r_max "
                f"({self.adaptive_r_max})"
            )
        if self.reacquire_fixes in (1, 2):
            raise ValueError(
                f"reacquire_fixes = {self.reacquire_fixes}: 0 (never) or at least 3 fixes"
            )

    @property
    def sample_period(self) -> float:
        """T_s of the predictions, s (inf: one per fix); needs sample_s resolved, as
        `SimParams.tracking` gives it."""
        if self.predict_per_fix:
            return math.inf
        if self.sample_s <= 0.0:
            raise ValueError("filter.sample_s = 0 means the control step: use SimParams.tracking")
        return self.sample_s


class DiverMotion(StrEnum):
    CONSTANT = "constant"
    WANDER = "wander"
    SCRIPTED = "scripted"


Leg = tuple[Annotated[float, _in(0.0, 1e5, "s, leg duration")], Velocity3]


@_params
class DiverParams:
    p0_n: Vec3 = (5.0, 5.0, 20.0)  # m
    v0_n: Velocity3 = (0.1, 0.1, 0.0)  # m/s
    motion: DiverMotion = DiverMotion.CONSTANT
    wander_accel: Annotated[float, _in(0.0, 1.0, "m/s^2, random acceleration std")] = 0.02
    wander_tau_s: Annotated[float, _in(0.1, 1000.0, "s, its correlation time")] = 20.0
    speed_max: Annotated[float, _in(0.0, 3.0, "m/s")] = 0.5
    depth_min: Annotated[float, _in(0.0, 1e4, "m")] = 2.0
    depth_max: Annotated[float, _in(0.0, 1e4, "m")] = 40.0
    legs: tuple[Leg, ...] = ()  # scripted: (duration, v_n) in order, the last one holds

    def __post_init__(self):
        if self.depth_min > self.depth_max:
            raise ValueError(f"depth_min ({self.depth_min}) exceeds depth_max ({self.depth_max})")
        if not self.depth_min <= self.p0_n[2] <= self.depth_max:
            raise ValueError(
                f"the diver's start depth p0_n[2] = {self.p0_n[2]} m is outside "
                f"depth_min..depth_max = {self.depth_min}..{self.depth_max} m"
            )


@_params
class CurrentParams:
    v_n: Velocity3 = (0.15, -0.1, 0.0)  # m/s, mean current V_c in {N}
    varying: bool = False
    sigma: Annotated[float, _in(0.0, 1.0, "m/s, Gauss-Markov stationary std")] = 0.02
    tau_s: Annotated[float, _in(1.0, 1e5, "s, correlation time")] = 120.0


Angle = Annotated[float, _in(-7.0, 7.0, "rad")]
Rate = Annotated[float, _in(-2.0, 2.0, "rad/s")]


@_params
class InitialState:
    eta0: tuple[Coord, Coord, Coord, Angle, Angle, Angle] = (15.0, 15.0, 30.0, 0.0, 0.0, 0.0)
    nu0: tuple[Speed, Speed, Speed, Rate, Rate, Rate] = (0.0,) * 6


@_params
class SimParams:
    """Everything `step` needs. `vehicle` is the plant; `nominal` is what the controller and
    observer know: the plant perturbed by `model_error`, drawn from `seed`."""

    dt: Annotated[float, _in(0.001, 0.05, "s, integration and control step")] = 0.01
    duration: Annotated[float, _in(0.1, 36000.0, "s, length of `run`")] = 200.0
    seed: Annotated[int, Field(ge=0, le=2**31 - 1, description="random seed")] = 0
    log_every: Annotated[int, Field(ge=1, le=1000, description="steps per logged row")] = 10
    model_error: Annotated[float, _in(0.0, 0.5, "fraction, nominal model error")] = 0.1
    vehicle: VehicleParams = field(default_factory=VehicleParams)
    gains: Gains = field(default_factory=Gains)
    guidance: GuidanceParams = field(default_factory=GuidanceParams)
    sensors: SensorParams = field(default_factory=SensorParams)
    filter: FilterParams = field(default_factory=FilterParams)
    diver: DiverParams = field(default_factory=DiverParams)
    current: CurrentParams = field(default_factory=CurrentParams)
    initial: InitialState = field(default_factory=InitialState)

    @cached_property
    def nominal(self) -> VehicleParams:
        return self.vehicle.perturbed(self.model_error, generator(self.seed, Source.MODEL))

    @cached_property
    def tracking(self) -> FilterParams:
        """`filter` with its sampling time resolved (sample_s = 0: the control step dt)."""
        if self.filter.sample_s > 0.0:
            return self.filter
        return replace(self.filter, sample_s=self.dt)

    @cached_property
    def site(self) -> np.ndarray:
        return _frozen(self.guidance.site_n)

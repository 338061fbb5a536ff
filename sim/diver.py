"""True diver motion: the paper's constant velocity, a wandering swimmer, or scripted legs.

Diver state: p_n (3,) m and v_n (3,) m/s in {N}; `a_n` (3,) m/s^2 is the wandering
swimmer's correlated acceleration. Whatever the motion, the diver's depth stays in
[depth_min, depth_max]: at a bound the vertical velocity stops (a diver does not swim
through the seabed or out of the water).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from sim.params import DiverMotion, DiverParams


class DiverState(NamedTuple):
    p_n: np.ndarray
    v_n: np.ndarray
    a_n: np.ndarray

    @staticmethod
    def initial(dp: DiverParams) -> DiverState:
        return DiverState(
            p_n=np.array(dp.p0_n, float), v_n=np.array(dp.v0_n, float), a_n=np.zeros(3)
        )


def scripted_velocity(dp: DiverParams, t: float) -> np.ndarray | None:
    """Velocity of the scripted leg active at time t (the last leg holds), or None."""
    elapsed = 0.0
    for duration, v_n in dp.legs:
        elapsed += duration
        if t < elapsed:
            return np.array(v_n, float)
    return np.array(dp.legs[-1][1], float) if dp.legs else None


def step_diver(
    dp: DiverParams, s: DiverState, t: float, dt: float, noise: np.ndarray | None
) -> DiverState:
    """Advance the diver by dt (exact for constant velocity within the depth bounds).
    `noise`: 3 standard normals, read by the wandering swimmer only."""
    if dp.motion is DiverMotion.WANDER:
        return _wander(dp, s, dt, noise)
    v = s.v_n
    if dp.motion is DiverMotion.SCRIPTED:
        scripted = scripted_velocity(dp, t)
        v = s.v_n if scripted is None else scripted
    p = s.p_n + v * dt
    if not dp.depth_min <= p[2] <= dp.depth_max:
        p[2] = clamp_depth(dp, p[2])
        v = v.copy()
        v[2] = 0.0
    return DiverState(p_n=p, v_n=v, a_n=s.a_n)


def clamp_depth(dp: DiverParams, depth: float) -> float:
    return min(max(depth, dp.depth_min), dp.depth_max)


def _wander(dp: DiverParams, s: DiverState, dt: float, noise3: np.ndarray) -> DiverState:
    """Smooth random swimmer: Gauss-Markov acceleration (std wander_accel, time constant
    wander_tau_s), speed capped at speed_max, depth kept in [depth_min, depth_max]."""
    decay = math.exp(-dt / dp.wander_tau_s)
    noise = dp.wander_accel * math.sqrt(1.0 - decay * decay)
    a = decay * s.a_n + noise * noise3
    a[2] *= 0.3  # divers change depth far less than they swim horizontally
    v = s.v_n + a * dt
    speed = math.sqrt(v @ v)
    if speed > dp.speed_max:
        v *= dp.speed_max / speed
    p = s.p_n + v * dt
    if not dp.depth_min <= p[2] <= dp.depth_max:
        p[2] = clamp_depth(dp, p[2])
        v[2], a[2] = 0.0, -a[2]
    return DiverState(p_n=p, v_n=v, a_n=a)

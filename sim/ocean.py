"""The true ocean current V_c (irrotational, inertial, paper Section V-A).

Constant by default; optionally a first-order Gauss-Markov variation around the mean.
The current is an input to the plant, never a global.
"""

from __future__ import annotations

import math

import numpy as np

from sim.params import CurrentParams


def initial_current(cp: CurrentParams) -> np.ndarray:
    return np.array(cp.v_n, float)


def step_current(
    cp: CurrentParams, current_n: np.ndarray, dt: float, noise: np.ndarray | None
) -> np.ndarray:
    """Constant, or V_c <- mean + a (V_c - mean) + sigma sqrt(1 - a^2) n, a = exp(-dt/tau),
    with n the 3 standard normals `noise` (read only when the current varies)."""
    if not cp.varying:
        return np.array(cp.v_n, float)
    mean = np.array(cp.v_n, float)
    a = math.exp(-dt / cp.tau_s)
    step = cp.sigma * math.sqrt(1.0 - a * a) * noise
    step[2] *= 0.2  # the vertical component varies far less
    return mean + a * (current_n - mean) + step

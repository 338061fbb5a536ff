"""Windows of recent log rows, thinned to a bounded number of points (plots, trails)."""

from __future__ import annotations

import numpy as np

from sim.log import INDEX, Log


def recent_rows(log: Log, names: tuple[str, ...], window_s: float, max_points: int) -> np.ndarray:
    """(k, len(names)) of the rows of the last `window_s` of sim time, every n-th row so
    that k <= max_points, always ending with the newest row."""
    n = log.n
    if n == 0:
        return np.zeros((0, len(names)))
    t = log.data[:n, INDEX["t"]]
    first = int(np.searchsorted(t, t[-1] - window_s))
    stride = max(1, -(-(n - first) // max_points))
    start = n - 1 - (n - 1 - first) // stride * stride  # the newest row is the last
    return log.data[start:n:stride][:, [INDEX[name] for name in names]]  # np.ix_: 4x the time

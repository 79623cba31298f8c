"""The exact grid traversal of :meth:`posenoise.datasets.navigation.NavGrid.segment_free_fraction`,
compiled with numba.

The agent checks one segment per step (every step of every tour and VO pair episode), where a
vectorised numpy version spent about 0.3 ms a call in numpy's per-call overhead: 6 s of a 70 s smoke
study on one thread. This loop does the same float64 operations in the same order (no fast-math), so
it gives the same parameters.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def _navigable(free, x_min, z_min, cell_size, x, z):  # pragma: no cover - compiled
    r = np.floor((z - z_min) / cell_size)
    c = np.floor((x - x_min) / cell_size)
    if r >= 0 and r < free.shape[0] and c >= 0 and c < free.shape[1]:
        return free[np.int64(r), np.int64(c)]
    return False


@njit(cache=True, nogil=True)
def free_fractions(a, b, free, x_min, z_min, cell_size, t_eps, t_free, t_prev):  # pragma: no cover - compiled
    """For each segment ``a[i] -> b[i]``: the parameters ``t`` of its crossings of the grid lines
    (``t = (k - p0) / (p1 - p0)`` for the integer grid coordinates ``k`` strictly between the ends,
    per axis), sorted with 0 and 1; each piece between two is looked up at its midpoint. Pieces of
    length ``<= t_eps`` are corner touches, skipped (all of them: the first piece counts).
    ``t_free[i]``: the start of the first blocked piece (1.0 when none); ``t_prev[i]``: the midpoint
    of the last free piece before it (-1.0 when none)."""
    for i in range(a.shape[0]):
        p = ((a[i, 0] - x_min) / cell_size, (a[i, 1] - z_min) / cell_size)
        q = ((b[i, 0] - x_min) / cell_size, (b[i, 1] - z_min) / cell_size)
        lo, counts = np.empty(2), np.zeros(2, np.int64)
        for ax in range(2):
            lo[ax] = np.floor(min(p[ax], q[ax])) + 1.0
            counts[ax] = np.int64(max(np.ceil(max(p[ax], q[ax])) - 1.0 - lo[ax] + 1.0, 0.0))
        t = np.empty(2 + counts[0] + counts[1])
        t[0], t[1] = 0.0, 1.0
        n = 2
        for ax in range(2):
            d = q[ax] - p[ax]
            for j in range(counts[ax]):
                t[n] = min(max((lo[ax] + j - p[ax]) / d, 0.0), 1.0)
                n += 1
        t.sort()
        pieces = n - 1
        any_real = False
        for j in range(pieces):
            if t[j + 1] - t[j] > t_eps:
                any_real = True
                break
        t_free[i], t_prev[i] = 1.0, -1.0
        for j in range(pieces):
            if not (t[j + 1] - t[j] > t_eps or (j == 0 and not any_real)):
                continue
            mid = 0.5 * (t[j] + t[j + 1])
            if _navigable(free, x_min, z_min, cell_size, a[i, 0] + mid * (b[i, 0] - a[i, 0]),
                          a[i, 1] + mid * (b[i, 1] - a[i, 1])):
                t_prev[i] = mid
            else:
                t_free[i] = t[j]
                break

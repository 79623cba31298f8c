"""The exact grid traversal of :meth:`posenoise.datasets.navigation.NavGrid.segment_free_fraction`
and the agent's step (:func:`posenoise.datasets.agent.step_pose`), compiled with numba.

The agent checks one segment per step (every step of every tour, noise protocol and VO pair
episode), where a vectorised numpy version spent about 0.3 ms a call in numpy's per-call overhead:
6 s of a 70 s smoke study on one thread. The step itself (the SE(2) target, the traversal, the slide
along the walls) then still took about 0.1 ms of small numpy calls, 8 of the 16 s that twenty
generated tours took; :func:`step_motion` does it in one call. These loops do the same float64
operations in the same order as the numpy code they replace (no fast-math; ``np.cos``, ``np.sin``,
``np.hypot`` and ``np.mod`` are the same libm results numpy gives on this host), so they give the
same poses bit for bit.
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


T_EPS = 1e-12  # intervals of a segment shorter than this fraction are corner touches


@njit(cache=True, nogil=True)
def navigable_point(free, x_min, z_min, cell_size, x, z):  # pragma: no cover - compiled
    """Whether the point ``(x, z)`` lies in a free cell (outside the grid: not)."""
    return _navigable(free, x_min, z_min, cell_size, x, z)


@njit(cache=True, nogil=True)
def _segment(ax, az, bx, bz, free, x_min, z_min, cell_size, t_eps):  # pragma: no cover - compiled
    """``(t_free, t_prev)`` of one segment ``a -> b`` (:func:`free_fractions`)."""
    p = ((ax - x_min) / cell_size, (az - z_min) / cell_size)
    q = ((bx - x_min) / cell_size, (bz - z_min) / cell_size)
    lo, counts = np.empty(2), np.zeros(2, np.int64)
    for ax_ in range(2):
        lo[ax_] = np.floor(min(p[ax_], q[ax_])) + 1.0
        counts[ax_] = np.int64(max(np.ceil(max(p[ax_], q[ax_])) - 1.0 - lo[ax_] + 1.0, 0.0))
    t = np.empty(2 + counts[0] + counts[1])
    t[0], t[1] = 0.0, 1.0
    n = 2
    for ax_ in range(2):
        d = q[ax_] - p[ax_]
        for j in range(counts[ax_]):
            t[n] = min(max((lo[ax_] + j - p[ax_]) / d, 0.0), 1.0)
            n += 1
    t.sort()
    pieces = n - 1
    any_real = False
    for j in range(pieces):
        if t[j + 1] - t[j] > t_eps:
            any_real = True
            break
    t_free, t_prev = 1.0, -1.0
    for j in range(pieces):
        if not (t[j + 1] - t[j] > t_eps or (j == 0 and not any_real)):
            continue
        mid = 0.5 * (t[j] + t[j + 1])
        if _navigable(free, x_min, z_min, cell_size, ax + mid * (bx - ax), az + mid * (bz - az)):
            t_prev = mid
        else:
            t_free = t[j]
            break
    return t_free, t_prev


@njit(cache=True, nogil=True)
def free_fractions(a, b, free, x_min, z_min, cell_size, t_eps, t_free, t_prev):  # pragma: no cover - compiled
    """For each segment ``a[i] -> b[i]``: the parameters ``t`` of its crossings of the grid lines
    (``t = (k - p0) / (p1 - p0)`` for the integer grid coordinates ``k`` strictly between the ends,
    per axis), sorted with 0 and 1; each piece between two is looked up at its midpoint. Pieces of
    length ``<= t_eps`` are corner touches, skipped (all of them: the first piece counts).
    ``t_free[i]``: the start of the first blocked piece (1.0 when none); ``t_prev[i]``: the midpoint
    of the last free piece before it (-1.0 when none)."""
    for i in range(a.shape[0]):
        t_free[i], t_prev[i] = _segment(a[i, 0], a[i, 1], b[i, 0], b[i, 1], free, x_min, z_min, cell_size, t_eps)


@njit(cache=True, nogil=True)
def _advance(free, x_min, z_min, cell_size, ax, az, bx, bz):  # pragma: no cover - compiled
    """Move from ``a`` towards ``b`` as far as the grid allows: ``(x, z, blocked)``; ``b`` itself when
    the whole segment is free, else a navigable point just before the first blocked cell (``a`` when
    the first piece is blocked)."""
    t_free, t_prev = _segment(ax, az, bx, bz, free, x_min, z_min, cell_size, T_EPS)
    if t_free >= 1.0:
        return bx, bz, False
    length = np.hypot(bx - ax, bz - az)
    t_stop = t_free - 1e-7 * cell_size / max(length, 1e-300)
    ex, ez = ax + t_stop * (bx - ax), az + t_stop * (bz - az)
    if t_stop <= 0.0 or not _navigable(free, x_min, z_min, cell_size, ex, ez):
        if t_prev > 0.0:
            ex, ez = ax + t_prev * (bx - ax), az + t_prev * (bz - az)
        else:
            ex, ez = ax, az
    return ex, ez, True


@njit(cache=True, nogil=True)
def _wrap(angle):  # pragma: no cover - compiled
    wrapped = np.mod(angle + np.pi, 2.0 * np.pi) - np.pi
    return wrapped - 2.0 * np.pi if wrapped >= np.pi else wrapped


@njit(cache=True, nogil=True)
def step_motion(free, x_min, z_min, cell_size, x, z, yaw, along, perp, rot, allow_sliding):  # pragma: no cover
    """One step of :func:`posenoise.datasets.agent.step_pose` from the navigable ``(x, z, yaw)``:
    the target ``compose(pose, (perp, -along, rot))``, its segment traversed, and on a collision
    the slide along each world axis (with ``allow_sliding``). Returns ``(x, z, yaw, collided)``."""
    c, s = np.cos(yaw), np.sin(yaw)
    bx, bz = perp, -along
    tx, tz, tyaw = x + (c * bx + s * bz), z + (-s * bx + c * bz), _wrap(yaw + rot)
    if along == 0.0 and perp == 0.0:
        return tx, tz, tyaw, False
    ex, ez, blocked = _advance(free, x_min, z_min, cell_size, x, z, tx, tz)
    if not blocked:
        return tx, tz, tyaw, False
    if allow_sliding:
        rx, rz = tx - ex, tz - ez
        best_x, best_z, best_move = ex, ez, 0.0
        if rx != 0.0:
            sx, sz, _ = _advance(free, x_min, z_min, cell_size, ex, ez, ex + rx, ez)
            if abs(sx - ex) > best_move:
                best_x, best_z, best_move = sx, sz, abs(sx - ex)
        if rz != 0.0:
            sx, sz, _ = _advance(free, x_min, z_min, cell_size, ex, ez, ex, ez + rz)
            if abs(sz - ez) > best_move:
                best_x, best_z, best_move = sx, sz, abs(sz - ez)
        ex, ez = best_x, best_z
    return ex, ez, tyaw, True

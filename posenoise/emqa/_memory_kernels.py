"""The per-point loop of the scene memory's projection (steps 2-3), compiled with numba.

Given the world coordinates of every pixel of a batch of frames, :func:`highest_points` keeps each
frame's highest point per map cell in one pass over the pixels and one table of ``rows x cols``
codes that it leaves as it found it. The torch version it replaced made about twenty full-size
passes (cell, height filter, code, a scatter-min into a dense ``frames x cells`` table, a scan of
that table for the occupied cells) and was half of ``memory bench``'s projection time on the 2-core
host. The arithmetic is the same IEEE float64 sequence as that version (no fast-math, so no fused
multiply-adds), so the cells, pixels and ties are the same.

The kernel runs on one thread and releases the GIL; :func:`posenoise.emqa.memory.project_frames`
splits a batch's frames over threads.
"""

from __future__ import annotations

import numpy as np
from numba import njit

NONE = np.iinfo(np.int64).max  # an empty slot of the cell table


@njit(cache=True, nogil=True)
def highest_points(depth, rx, ry, pose, top, x_min, z_min, cell_size, rows, cols, inv_quantum, q_max, pix_bits,
                   table, touched, out_cell, out_pixel, out_height, counts):  # pragma: no cover - compiled
    """Frame ``b`` of the ``(B, HW)`` depths: pixel ``p`` is the world point ``w_k = pose[b, k, 3] +
    d (pose[b, k, 0] rx[p] + pose[b, k, 1] ry[p] + pose[b, k, 2])`` (``k`` = x, y, z; evaluated in
    this order). Every pixel with ``d > 0``, ``w_y <= top[b]`` and a cell
    ``(floor((w_z - z_min) / cell_size), floor((w_x - x_min) / cell_size))`` inside the ``rows x cols``
    map competes for its cell with the code ``(top - w_y) inv_quantum`` (clamped to ``[0, q_max]``,
    truncated) ``<< pix_bits | p``; the smallest wins (the highest point, ties to the lowest pixel).
    Writes the winners' cells (ascending), pixels and heights ``w_y`` frame after frame into
    ``out_*`` and each frame's count into ``counts``; returns the total.

    ``table`` (``rows * cols``, all ``NONE``) and ``touched`` (``HW``) are scratch; ``table`` is
    all ``NONE`` again on return. A NaN or infinite coordinate fails a comparison and is dropped.
    """
    ncells = rows * cols
    pix_mask = (1 << pix_bits) - 1
    m = 0
    for b in range(depth.shape[0]):
        n = 0
        t = top[b]
        R = pose[b]
        for p in range(depth.shape[1]):
            d = depth[b, p]
            y = R[1, 3] + d * (R[1, 0] * rx[p] + R[1, 1] * ry[p] + R[1, 2])
            if not (d > 0 and y <= t):
                continue
            c = np.floor((R[0, 3] + d * (R[0, 0] * rx[p] + R[0, 1] * ry[p] + R[0, 2]) - x_min) / cell_size)
            r = np.floor((R[2, 3] + d * (R[2, 0] * rx[p] + R[2, 1] * ry[p] + R[2, 2]) - z_min) / cell_size)
            if not (c >= 0 and c < cols and r >= 0 and r < rows):
                continue
            key = np.int64(r) * cols + np.int64(c)
            q = min(max((t - y) * inv_quantum, 0.0), q_max)
            code = (np.int64(q) << pix_bits) | p
            if table[key] == NONE:
                touched[n] = key
                n += 1
                table[key] = code
            elif code < table[key]:
                table[key] = code
        if ncells <= 16 * n:  # many points against the cells: a scan is cheaper than a sort
            k = 0
            for key in range(ncells):
                if table[key] != NONE:
                    touched[k] = key
                    k += 1
        else:
            touched[:n] = np.sort(touched[:n])
        for k in range(n):
            key = touched[k]
            p = table[key] & pix_mask
            d = depth[b, p]
            out_cell[m + k] = key
            out_pixel[m + k] = p
            out_height[m + k] = R[1, 3] + d * (R[1, 0] * rx[p] + R[1, 1] * ry[p] + R[1, 2])
            table[key] = NONE
        counts[b] = n
        m += n
    return m

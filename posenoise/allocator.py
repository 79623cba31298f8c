"""The C allocator's thresholds for a posenoise process (glibc's malloc; elsewhere nothing changes).

glibc's ``malloc`` gives a block above its mmap threshold fresh pages from the system, and gives the
top of its heap back when more than its trim threshold lies free there. The renderer allocates and
frees a few megabytes a batch (Open3D's result tensors of ``cast_rays``: 28 bytes a ray; the frames),
so by default every batch faults its memory in again: ``perf stat`` counted 479k page faults against
72k for the bare ``cast_rays`` loop over the same 3,200 128x128 frames, and ``sim bench`` lost about
0.03 of the bare rate to them (docs/benchmarks.md). Raising both thresholds keeps freed memory for the
next batch. PyTorch's CPU performance guide makes the same observation (and suggests jemalloc or
tcmalloc, which are not installed here).

The ``posenoise`` command calls :func:`keep_freed_memory` at start-up; a library user can call it
too. The bytes any computation produces do not depend on it.
"""

from __future__ import annotations

import ctypes
import os
from typing import Mapping

from posenoise.errors import PosenoiseError

MMAP_THRESHOLD_BYTES = 32 << 20
"""Blocks up to this size come from the heap (glibc's largest allowed mmap threshold on 64-bit)."""
TRIM_THRESHOLD_BYTES = 512 << 20
"""Up to this much free memory stays at the top of the heap instead of going back to the system."""

_M_TRIM_THRESHOLD = -1  # glibc's mallopt parameter numbers (malloc.h)
_M_MMAP_THRESHOLD = -3
_INT_MAX = 2**31 - 1  # mallopt takes a C int


def user_tunables(env: Mapping[str, str]) -> bool:
    """Whether ``env`` sets glibc malloc's thresholds or tunables itself."""
    return ("MALLOC_MMAP_THRESHOLD_" in env or "MALLOC_TRIM_THRESHOLD_" in env
            or "glibc.malloc." in env.get("GLIBC_TUNABLES", ""))


def keep_freed_memory(mmap_threshold_bytes: int = MMAP_THRESHOLD_BYTES,
                      trim_threshold_bytes: int = TRIM_THRESHOLD_BYTES) -> bool:
    """Set glibc's mmap and trim thresholds; returns whether they were set.

    Nothing is changed (False) off glibc, or when the environment already sets malloc's tunables
    (``glibc.malloc.*`` in ``GLIBC_TUNABLES``, ``MALLOC_MMAP_THRESHOLD_``, ``MALLOC_TRIM_THRESHOLD_``): the
    user's choice stands. False also when glibc refuses a value (the first may then be set already).
    """
    if not (0 < mmap_threshold_bytes <= MMAP_THRESHOLD_BYTES and 0 < trim_threshold_bytes <= _INT_MAX):
        raise PosenoiseError(f"the mmap threshold must lie in (0, {MMAP_THRESHOLD_BYTES}] bytes and the trim threshold "
                             f"in (0, {_INT_MAX}]. Got {mmap_threshold_bytes}, {trim_threshold_bytes}")
    try:
        libc = os.confstr("CS_GNU_LIBC_VERSION") or ""
    except (AttributeError, ValueError, OSError):
        libc = ""
    if not libc.startswith("glibc"):
        return False
    if user_tunables(os.environ):
        return False
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    return bool(mallopt(_M_MMAP_THRESHOLD, int(mmap_threshold_bytes))) and bool(
        mallopt(_M_TRIM_THRESHOLD, int(trim_threshold_bytes)))

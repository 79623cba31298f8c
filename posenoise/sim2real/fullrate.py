"""Open3D's motion between kept frames, from the full-rate stream.

The paper keeps every K-th frame (0.33 s apart at K = 10). Open3D's RGB-D odometry converges only
between frames a few degrees apart: on the shipped fr1/rpy frames it already ends 27 degrees off
when run straight between every 3rd frame. So the subsampling stays for what the memory sees, and
the motion from kept frame i to kept frame i+1 is chained over the sequence's frames between them
(:func:`full_rate_spans`): the frames grouped by the same association rules, put through the same
undistortion, blur filter and erosion. The kept-to-kept motion is the product of the consecutive
motions. A frame between that the blur filter drops (or that ``skip_bad`` skips as unreadable) is
left out of the chain, which then bridges it with one wider step: odometry on a blurred frame is
what the filter is there to avoid, and a two-frame gap is still small.

Each kept pair takes one path (:data:`PAIR_PATHS`, :func:`kept_pair_motion`):

- ``direct``: the two kept frames are adjacent in the stream, one odometry step that passed the gate;
- ``chained``: two or more steps, all passed the gate;
- ``fpfh_ransac``: a step failed the gate, and the global registration of the two kept frames'
  point clouds (:func:`posenoise.vo.classical.fpfh_registration_se3`) passed the same gate and its
  fitness floor;
- ``failed``: neither: the chain with each failed step as no motion, the consecutive rows' fallback.

The gate (:data:`MAX_STEP_M`, :data:`MAX_STEP_DEG`) is applied to each single estimate, a step or a
registration: a result beyond it is a wrong convergence that Open3D still reports as a success.
"""

from __future__ import annotations

import bisect
import logging
from dataclasses import dataclass
from typing import Any, Callable, Iterable, Iterator

import numpy as np

from posenoise.datasets.tum import (Preprocessed, TumError, TumSequence, erode_depth, laplacian_variance, load_frame,
                                    undistort_frame)
from posenoise.vo.classical import Registration

__all__ = ["MAX_STEP_DEG", "MAX_STEP_M", "OPEN3D_FRAMES", "PAIR_PATHS", "PairMotion", "Span", "chain_kept_pairs",
           "compose", "full_rate_spans", "kept_pair_motion", "kept_spans"]

logger = logging.getLogger(__name__)

PAIR_PATHS = ("direct", "chained", "fpfh_ransac", "failed")
OPEN3D_FRAMES = ("full", "kept")  # chain over the full-rate stream, or odometry straight between kept frames
MAX_STEP_M = 0.5
MAX_STEP_DEG = 30.0

Odometry = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]
Register = Callable[[np.ndarray, np.ndarray], Registration]


@dataclass(frozen=True, eq=False)
class Span:
    """The frames from one kept frame to the next that the stream has, both ends included:
    ``rgb (k + 1, H, W, 3)``, ``depth (k + 1, H, W)``, their RGB ``stamps``, and the frames between
    that were left out (``skipped``: ``{"stamp", "reason"}``, reason ``blur`` or ``unreadable``)."""

    rgb: np.ndarray
    depth: np.ndarray
    stamps: np.ndarray
    skipped: tuple[dict[str, Any], ...] = ()


@dataclass(frozen=True, eq=False)
class PairMotion:
    """The motion from one kept frame to the next (4x4, the pose of the second in the first, OpenCV
    axes), the path it took (:data:`PAIR_PATHS`), its odometry steps and how many failed the gate,
    and the registration's result where one was tried."""

    motion: np.ndarray
    path: str
    steps: int
    failed_steps: int
    registration: Registration | None = None

    def record(self) -> dict[str, Any]:
        """This pair as a ``results.json`` entry."""
        out: dict[str, Any] = {"path": self.path, "steps": self.steps, "failed_steps": self.failed_steps}
        if self.registration is not None:
            r = self.registration
            out["registration"] = {"fitness": r.fitness, "inlier_rmse": r.inlier_rmse, "accepted": r.accepted}
        return out


def compose(motions: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """The product ``M_0 M_1 ... M_k-1`` of ``(k, 4, 4)`` consecutive motions, each failed step
    (``ok`` false) taken as no motion."""
    out = np.eye(4)
    for m, good in zip(np.asarray(motions, dtype=np.float64), np.asarray(ok, dtype=bool)):
        if good:
            out = out @ m
    return out


def kept_pair_motion(rgb: np.ndarray, depth: np.ndarray, odometry: Odometry,
                     register: Register | None = None) -> PairMotion:
    """One kept pair's motion over its span's ``k + 1`` frames (module docstring's paths).

    Args:
        odometry: ``(rgb, depth) -> (motions (k, 4, 4), ok (k,))`` between consecutive frames, gated.
        register: ``(depth_first, depth_last) -> Registration``, the wide-baseline fallback; None: none.
    """
    motions, ok = odometry(rgb, depth)
    ok = np.asarray(ok, dtype=bool)
    steps, failed = int(ok.size), int((~ok).sum())
    if failed == 0:
        return PairMotion(compose(motions, ok), "direct" if steps == 1 else "chained", steps, 0)
    reg = register(depth[0], depth[-1]) if register is not None else None
    if reg is not None and reg.accepted:
        return PairMotion(np.asarray(reg.motion, dtype=np.float64), "fpfh_ransac", steps, failed, reg)
    return PairMotion(compose(motions, ok), "failed", steps, failed, reg)


def chain_kept_pairs(spans: Iterable[Span], odometry: Odometry,
                     register: Register | None = None) -> tuple[np.ndarray, list[dict[str, Any]]]:
    """``(motions (N - 1, 4, 4), per-pair records)`` over the spans of the N kept frames, in order."""
    motions, records = [], []
    for s in spans:
        p = kept_pair_motion(s.rgb, s.depth, odometry, register)
        motions.append(p.motion)
        rec = {"from": float(s.stamps[0]), "to": float(s.stamps[-1]), **p.record()}
        if s.skipped:
            rec["skipped"] = list(s.skipped)
        records.append(rec)
        logger.debug("kept pair %.6f -> %.6f: %s (%d steps, %d failed)", s.stamps[0], s.stamps[-1], p.path, p.steps,
                     p.failed_steps)
    return (np.stack(motions) if motions else np.zeros((0, 4, 4))), records


def kept_spans(pre: Preprocessed) -> Iterator[Span]:
    """The kept frames' pairs alone: odometry straight from one kept frame to the next."""
    for i in range(len(pre.frames) - 1):
        yield Span(pre.rgb[i:i + 2], pre.depth[i:i + 2], pre.stamps[i:i + 2])


def full_rate_spans(seq: TumSequence, pre: Preprocessed, *, blur: float, erode: int, undistort: bool,
                    skip_bad: bool) -> Iterator[Span]:
    """For each pair of consecutive kept frames of ``pre``, the span of ``seq``'s frames between them.

    The frames between are read and preprocessed as :func:`posenoise.datasets.tum.preprocess` does
    the kept ones (``undistort``, the ``blur`` threshold, ``erode``); the kept ends are ``pre``'s own
    images. A frame between under the blur threshold is left out (module docstring), and so is an
    unreadable one where ``skip_bad`` (else its error stops the run). One span at a time is in
    memory.
    """
    frames = sorted(seq.frames, key=lambda f: f.index)
    indices = [f.index for f in frames]
    # frames of the every-K subset that preprocessing already dropped: not read again
    known = {s: "blur" for s in pre.report.get("blur", {}).get("dropped", [])}
    known.update({u["stamp"]: "unreadable" for u in pre.report.get("unreadable", [])})
    for i in range(len(pre.frames) - 1):
        a, b = pre.frames[i].index, pre.frames[i + 1].index
        rgbs, depths, stamps, skipped = [pre.rgb[i]], [pre.depth[i]], [pre.frames[i].stamp], []
        for f in frames[bisect.bisect_right(indices, a):bisect.bisect_left(indices, b)]:
            if f.stamp in known:
                skipped.append({"stamp": f.stamp, "reason": known[f.stamp]})
                continue
            try:
                rgb, depth = load_frame(f, seq.camera)
            except TumError as exc:
                if not skip_bad:
                    raise
                logger.warning("%s (frame %.6f left out of the odometry chain)", exc, f.stamp)
                skipped.append({"stamp": f.stamp, "reason": "unreadable"})
                continue
            if undistort:
                rgb, depth = undistort_frame(rgb, depth, seq.camera)
            if laplacian_variance(rgb) < blur:
                skipped.append({"stamp": f.stamp, "reason": "blur"})
                continue
            rgbs.append(rgb)
            depths.append(erode_depth(depth, erode))
            stamps.append(f.stamp)
        rgbs.append(pre.rgb[i + 1])
        depths.append(pre.depth[i + 1])
        stamps.append(pre.frames[i + 1].stamp)
        yield Span(np.stack(rgbs), np.stack(depths), np.array(stamps), tuple(skipped))

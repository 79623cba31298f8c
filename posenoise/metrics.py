"""Trajectory metrics: timestamp association, Umeyama alignment, APE / RPE (evo-exact), EMQA RMSE;
map metrics: semantic-map mIoU / accuracy / boundary F1 (SMNet's definitions), answer-map IoU /
recall / precision (EMQA).

APE and RPE follow evo 1.38 (``evo/core/sync.py``, ``geometry.py``, ``filters.py``,
``metrics.py``) step for step, vectorised, so their figures agree with ``evo_ape`` / ``evo_rpe``
to rounding; the tests run evo beside them. The EMQA per-axis RMSE follows the authors'
evaluation script (EMQA supplementary, section 6).

Every function is a pure function of arrays or :class:`~posenoise.geometry.Trajectory` records.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from posenoise.errors import PosenoiseError
from posenoise.geometry import Trajectory, relative_se3, wrap_angle

__all__ = [
    "MetricsError",
    "Align",
    "DeltaUnit",
    "Alignment",
    "PoseErrorResult",
    "EmqaRmse",
    "associate",
    "associate_trajectories",
    "umeyama",
    "align_trajectory",
    "error_statistics",
    "ape",
    "rpe",
    "rpe_pairs",
    "rotation_angle",
    "RPE_RELATIONS",
    "emqa_rmse",
    "confusion_matrix",
    "SegmentationScores",
    "segmentation_scores",
    "boundary_counts",
    "boundary_f1",
    "AnswerScores",
    "answer_scores",
    "average_precision",
]

STATISTICS = ("rmse", "mean", "median", "std", "min", "max")


class MetricsError(PosenoiseError, ValueError):
    """Trajectories that cannot be compared: no common timestamps, too few poses, degenerate data."""


class Align(enum.Enum):
    """How the estimate is aligned to the reference before APE / RPE (evo's ``-a`` / ``-a -s``)."""

    NONE = "none"
    SE3 = "se3"
    SIM3 = "sim3"

    @classmethod
    def parse(cls, value: "Align | str") -> "Align":
        if isinstance(value, cls):
            return value
        try:
            return cls(str(value).lower())
        except ValueError:
            raise MetricsError(f"align must be one of none, se3, sim3. Got {value!r}") from None


class DeltaUnit(enum.Enum):
    """Unit of the RPE delta: poses (frames) or travelled path length (metres)."""

    FRAMES = "frames"
    METERS = "meters"

    @classmethod
    def parse(cls, value: "DeltaUnit | str") -> "DeltaUnit":
        if isinstance(value, cls):
            return value
        aliases = {"f": "frames", "frame": "frames", "m": "meters", "metres": "meters", "meter": "meters"}
        text = str(value).lower()
        try:
            return cls(aliases.get(text, text))
        except ValueError:
            raise MetricsError(f"delta unit must be 'frames' or 'meters'. Got {value!r}") from None


# --------------------------------------------------------------------------------------------
# Association
# --------------------------------------------------------------------------------------------


def _match_sorted(stamps_1: np.ndarray, stamps_2: np.ndarray, max_diff: float) -> tuple[np.ndarray, np.ndarray]:
    """evo's binary-search matching (``matching_time_indices``, sorted ``stamps_2``), vectorised.

    For each ``stamps_1`` entry: the neighbours of its right insertion point; the upper one wins
    only when strictly closer, so ties go to the earlier stamp; both must be within ``max_diff``.
    """
    n2 = stamps_2.shape[0]
    in_range = (stamps_1 >= stamps_2[0] - max_diff) & (stamps_1 <= stamps_2[-1] + max_diff)
    upper = np.minimum(np.searchsorted(stamps_2, stamps_1, side="right"), n2 - 1)
    diff_ub = stamps_2[upper] - stamps_1
    diff_lb = np.where(upper > 0, stamps_1 - stamps_2[np.maximum(upper - 1, 0)], np.inf)
    take_upper = (diff_ub <= max_diff) & (diff_ub < diff_lb)
    take_lower = ~take_upper & (diff_lb <= max_diff) & (diff_lb <= diff_ub)
    keep = in_range & (take_upper | take_lower)
    best = np.where(take_upper, upper, upper - 1)
    return np.flatnonzero(keep), best[keep]


def _match_unsorted(stamps_1: np.ndarray, stamps_2: np.ndarray, max_diff: float) -> tuple[np.ndarray, np.ndarray]:
    """evo's linear fallback for unsorted ``stamps_2``: the first index of the smallest difference."""
    best = np.empty(stamps_1.shape[0], dtype=np.intp)
    best_diff = np.empty(stamps_1.shape[0])
    chunk = max(1, 2_000_000 // max(1, stamps_2.shape[0]))
    for lo in range(0, stamps_1.shape[0], chunk):
        diffs = np.abs(stamps_2[None, :] - stamps_1[lo : lo + chunk, None])
        best[lo : lo + chunk] = np.argmin(diffs, axis=1)
        best_diff[lo : lo + chunk] = diffs[np.arange(diffs.shape[0]), best[lo : lo + chunk]]
    keep = best_diff <= max_diff
    return np.flatnonzero(keep), best[keep]


def associate(
    stamps_ref: np.ndarray, stamps_est: np.ndarray, *, max_diff: float = 0.01, offset: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """Associate two timestamp sequences by nearest time, as evo's ``associate_trajectories``.

    The sequence with fewer stamps drives (ties: the estimate drives), so none of its stamps is
    used twice; each of its stamps takes the nearest stamp of the other sequence if the
    difference is at most ``max_diff``. ``offset`` (seconds) is added to the estimate's stamps.

    Args:
        stamps_ref: ``(N,)`` reference timestamps, seconds.
        stamps_est: ``(M,)`` estimate timestamps, seconds.
        max_diff: largest accepted time difference, seconds (evo's default 0.01).
        offset: time offset added to ``stamps_est`` before matching, seconds.

    Returns:
        ``(idx_ref, idx_est)``: equal-length integer arrays of matched indices, ordered by the
        driving sequence.

    Raises:
        MetricsError: negative ``max_diff``, or no stamp pair within ``max_diff``.
    """
    ref = np.asarray(stamps_ref, dtype=np.float64)
    est = np.asarray(stamps_est, dtype=np.float64)
    if ref.ndim != 1 or est.ndim != 1 or ref.size == 0 or est.size == 0:
        raise MetricsError(f"timestamps must be non-empty 1-D arrays. Got shapes {ref.shape} and {est.shape}")
    if not max_diff >= 0:
        raise MetricsError(f"max_diff must be >= 0 seconds. Got {max_diff}")
    est_longer = est.size > ref.size
    short, long_ = (ref, est + offset) if est_longer else (est, ref - offset)
    match = _match_sorted if np.all(np.diff(long_) >= 0) else _match_unsorted
    idx_short, idx_long = match(short, long_, float(max_diff))
    if idx_short.size == 0:
        raise MetricsError(
            f"found no matching timestamps between reference and estimate with max. time diff "
            f"{max_diff} s and offset {offset} s (reference {ref[0]:.6f}..{ref[-1]:.6f}, "
            f"estimate {est[0]:.6f}..{est[-1]:.6f})"
        )
    return (idx_short, idx_long) if est_longer else (idx_long, idx_short)


def associate_trajectories(
    ref: Trajectory, est: Trajectory, *, max_diff: float = 0.01, offset: float = 0.0
) -> tuple[Trajectory, Trajectory]:
    """The matched sub-trajectories of :func:`associate`, pose for pose."""
    idx_ref, idx_est = associate(ref.timestamps, est.timestamps, max_diff=max_diff, offset=offset)
    return ref.subset(idx_ref), est.subset(idx_est)


# --------------------------------------------------------------------------------------------
# Alignment
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Alignment:
    """A similarity transform ``p -> scale * rotation @ p + translation`` applied to the estimate."""

    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))
    translation: np.ndarray = field(default_factory=lambda: np.zeros(3))
    scale: float = 1.0

    def as_dict(self) -> dict:
        return {"rotation": self.rotation.tolist(), "translation": self.translation.tolist(), "scale": self.scale}


def umeyama(x: np.ndarray, y: np.ndarray, *, with_scale: bool = False) -> Alignment:
    """Least-squares similarity (or rigid) transform mapping points ``x`` onto ``y``.

    Umeyama, "Least-squares estimation of transformation parameters between two point
    patterns", IEEE PAMI 1991: means (eq. 34, 35), variance of x (eq. 36), covariance
    ``Sigma_xy`` (eq. 38), its SVD ``U D V^T``, ``S = diag(1, .., det(U) det(V))`` (eq. 43),
    ``R = U S V^T`` (eq. 40), ``c = tr(D S) / sigma_x^2`` (eq. 42), ``t = mu_y - c R mu_x`` (eq. 41).

    Args:
        x: ``(N, m)`` points to move (the estimate).
        y: ``(N, m)`` target points (the reference).
        with_scale: estimate the scale ``c`` too (Sim(m)); else ``c = 1`` (SE(m)).

    Raises:
        MetricsError: shapes differ, or the covariance has rank below ``m - 1`` (too few or
            collinear points), where the rotation is not determined.
    """
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if x.shape != y.shape or x.ndim != 2:
        raise MetricsError(f"umeyama needs two (N, m) point sets of equal shape. Got {x.shape} and {y.shape}")
    n, m = x.shape
    mean_x, mean_y = x.mean(axis=0), y.mean(axis=0)
    xc, yc = x - mean_x, y - mean_y
    sigma_x = float(np.sum(xc * xc)) / n
    cov_xy = yc.T @ xc / n
    u, d, vt = np.linalg.svd(cov_xy)
    if np.count_nonzero(d > np.finfo(d.dtype).eps) < m - 1:
        raise MetricsError("degenerate point configuration (covariance rank < m - 1): alignment is not possible")
    s = np.eye(m)
    if np.linalg.det(u) * np.linalg.det(vt) < 0.0:
        s[m - 1, m - 1] = -1.0
    rotation = u @ s @ vt
    scale = float(np.trace(np.diag(d) @ s) / sigma_x) if with_scale else 1.0
    translation = mean_y - scale * rotation @ mean_x
    return Alignment(rotation, translation, scale)


def align_trajectory(est: Trajectory, ref: Trajectory, align: Align | str) -> tuple[Trajectory, Alignment]:
    """Align ``est`` onto ``ref`` (same length, associated) by Umeyama on the positions.

    The aligned poses are ``[R R_i | s R t_i + t]``: positions scaled then moved, orientations
    rotated (as evo's ``PosePath3D.align``).
    """
    mode = Align.parse(align)
    if len(est) != len(ref):
        raise MetricsError(f"alignment needs associated trajectories of equal length. Got {len(est)} and {len(ref)}")
    if mode is Align.NONE:
        return est, Alignment()
    result = umeyama(est.positions, ref.positions, with_scale=mode is Align.SIM3)
    poses = est.poses.copy()
    poses[:, :3, :3] = result.rotation @ est.rotations
    poses[:, :3, 3] = result.scale * est.positions @ result.rotation.T + result.translation
    return Trajectory(est.timestamps, poses, est.name), result


# --------------------------------------------------------------------------------------------
# APE / RPE
# --------------------------------------------------------------------------------------------


def error_statistics(errors: np.ndarray) -> dict[str, float]:
    """``rmse, mean, median, std, min, max`` (and ``sse``) of an error array, as evo reports them."""
    e = np.asarray(errors, dtype=np.float64)
    if e.size == 0:
        raise MetricsError("no errors to summarise (zero pose pairs)")
    return {
        "rmse": math.sqrt(float(np.mean(e * e))),
        "mean": float(np.mean(e)),
        "median": float(np.median(e)),
        "std": float(np.std(e)),
        "min": float(np.min(e)),
        "max": float(np.max(e)),
        "sse": float(np.sum(e * e)),
    }


@dataclass(frozen=True)
class PoseErrorResult:
    """Errors of one APE / RPE evaluation.

    Attributes:
        metric: ``"ape"`` or ``"rpe"``.
        errors: ``(K,)`` translation errors, metres (one per associated pose for APE, one per
            pose pair for RPE), or for an RPE with ``relation="angle_deg"`` rotation angles, degrees.
        stats: :func:`error_statistics` of ``errors``.
        timestamps: ``(K,)`` reference stamps of the errors (for RPE: of the pair's second pose).
        associated: number of associated poses.
        alignment: the transform applied to the estimate.
        align: the alignment mode.
        ref, est: the associated (and, for ``est``, aligned) trajectories.
    """

    metric: str
    errors: np.ndarray
    stats: dict[str, float]
    timestamps: np.ndarray
    associated: int
    alignment: Alignment
    align: Align
    ref: Trajectory
    est: Trajectory

    @property
    def pairs(self) -> int:
        """Number of errors: associated poses (APE) or pose pairs (RPE)."""
        return int(self.errors.size)

    def summary(self) -> dict[str, float | int]:
        """The CLI's ``--json`` object: ``rmse, mean, median, std, min, max, pairs``."""
        return {**{k: self.stats[k] for k in STATISTICS}, "pairs": self.pairs}


def _prepare(ref: Trajectory, est: Trajectory, align, max_diff: float, offset: float):
    ref_a, est_a = associate_trajectories(ref, est, max_diff=max_diff, offset=offset)
    est_aligned, alignment = align_trajectory(est_a, ref_a, align)
    return ref_a, est_aligned, alignment


def ape(
    ref: Trajectory, est: Trajectory, *, align: Align | str = Align.NONE, max_diff: float = 0.01, offset: float = 0.0
) -> PoseErrorResult:
    """Absolute pose error, translation part: ``|t_est,i - t_ref,i|`` after association and alignment.

    Same as ``evo_ape tum REF EST [-a [-s]] --t_max_diff max_diff --t_offset offset``.
    """
    mode = Align.parse(align)
    ref_a, est_a, alignment = _prepare(ref, est, mode, max_diff, offset)
    errors = np.linalg.norm(est_a.positions - ref_a.positions, axis=1)
    return PoseErrorResult(
        "ape", errors, error_statistics(errors), ref_a.timestamps, len(ref_a), alignment, mode, ref_a, est_a
    )


RPE_RELATIONS = ("trans", "angle_deg")


def rotation_angle(R: np.ndarray) -> np.ndarray:
    """``(*, 3, 3)`` rotations -> ``(*,)`` their angles in ``[0, pi]``, radians (``|log R|``).

    ``atan2(|vee(R - R^T)| / 2, (tr R - 1) / 2)``: accurate near 0 and near pi, where the
    ``arccos`` of the trace loses digits.
    """
    R = np.asarray(R, dtype=np.float64)
    skew = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], axis=-1)
    return np.arctan2(np.linalg.norm(skew, axis=-1) / 2.0, (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0)


def rpe_pairs(poses: np.ndarray, delta: float, unit: DeltaUnit | str, *, all_pairs: bool = False) -> np.ndarray:
    """Index pairs ``(i, j)`` of the RPE, chosen on ``poses`` ``(N, 4, 4)`` as evo chooses them.

    - frames: ``j = i + delta``; consecutive pairs ``(0, d), (d, 2d), ...``, or with ``all_pairs``
      every ``i``.
    - meters: consecutive: a pose is kept when the path travelled since the last kept pose
      reaches ``delta`` (the first pose is kept), pairs join kept poses; with ``all_pairs``, for
      every ``i`` the later pose whose path distance from ``i`` is nearest ``delta``, kept when
      within ``0.1 delta`` (evo's default relative tolerance).

    Returns:
        ``(K, 2)`` int array.
    """
    unit = DeltaUnit.parse(unit)
    n = poses.shape[0]
    if unit is DeltaUnit.FRAMES:
        if delta < 1 or float(delta) != int(delta):
            raise MetricsError(f"an RPE delta in frames must be a positive integer. Got {delta}")
        d = int(delta)
        starts = np.arange(max(n - d, 0)) if all_pairs else np.arange(0, n, d)[:-1]
        return np.stack([starts, starts + d], axis=1).astype(np.intp)
    if not delta > 0:
        raise MetricsError(f"an RPE delta in meters must be positive. Got {delta}")
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    if all_pairs:
        dist = np.concatenate([[0.0], np.cumsum(steps)])
        tol = 0.1 * delta
        out = []
        for i in range(n - 1):
            ahead = dist[i + 1 :] - dist[i]
            k = int(np.argmin(np.abs(ahead - delta)))
            if abs(ahead[k] - delta) <= tol:
                out.append((i, i + 1 + k))
        return np.array(out, dtype=np.intp).reshape(-1, 2)
    # Consecutive pairs: the running path resets at each kept pose, so it is a sequential scan
    # (float accumulation in the same order as evo's loop).
    kept = [0]
    path = 0.0
    for i, step in enumerate(steps.tolist(), start=1):
        path += step
        if path >= delta:
            kept.append(i)
            path = 0.0
    kept_arr = np.array(kept, dtype=np.intp)
    return np.stack([kept_arr[:-1], kept_arr[1:]], axis=1)


def rpe(
    ref: Trajectory,
    est: Trajectory,
    *,
    delta: float = 1,
    unit: DeltaUnit | str = DeltaUnit.FRAMES,
    align: Align | str = Align.NONE,
    all_pairs: bool = False,
    max_diff: float = 0.01,
    offset: float = 0.0,
    relation: str = "trans",
) -> PoseErrorResult:
    """Relative pose error, as ``evo_rpe tum REF EST -d delta -u f|m [-a [-s]] [-r angle_deg]``.

    For each pair ``(i, j)`` (chosen on the aligned estimate, evo's default):
    ``E = (Q_i^-1 Q_j)^-1 (P_i^-1 P_j)`` with Q the reference and P the estimate; the error is the
    norm of E's translation (``relation="trans"``, metres: evo's ``trans_part``) or the angle of
    E's rotation (``"angle_deg"``, degrees: evo's ``angle_deg``).
    """
    if relation not in RPE_RELATIONS:
        raise MetricsError(f"relation must be one of {', '.join(RPE_RELATIONS)}. Got {relation!r}")
    mode = Align.parse(align)
    ref_a, est_a, alignment = _prepare(ref, est, mode, max_diff, offset)
    pairs = rpe_pairs(est_a.poses, delta, unit, all_pairs=all_pairs)
    if pairs.shape[0] == 0:
        raise MetricsError(
            f"no pose pairs {delta} {DeltaUnit.parse(unit).value} apart among {len(est_a)} associated poses"
        )
    i, j = pairs[:, 0], pairs[:, 1]
    q_rel = relative_se3(ref_a.poses[i], ref_a.poses[j])
    p_rel = relative_se3(est_a.poses[i], est_a.poses[j])
    E = relative_se3(q_rel, p_rel)
    errors = np.linalg.norm(E[:, :3, 3], axis=1) if relation == "trans" else np.degrees(rotation_angle(E[:, :3, :3]))
    return PoseErrorResult(
        "rpe", errors, error_statistics(errors), ref_a.timestamps[j], len(ref_a), alignment, mode, ref_a, est_a
    )


# --------------------------------------------------------------------------------------------
# EMQA per-axis RMSE
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class EmqaRmse:
    """EMQA's per-axis pose RMSE (Table 2): mean over tours of each tour's RMSE.

    Attributes:
        x_m, z_m: mean over tours of ``sqrt(mean_t (x_est - x_gt)^2)``, metres (same for z).
        heading_rad: the same for the wrapped heading difference, radians.
        per_tour: ``(T, 3)`` per-tour RMSEs ``(x_m, z_m, heading_rad)``.
        steps: total number of poses compared.
    """

    x_m: float
    z_m: float
    heading_rad: float
    per_tour: np.ndarray
    steps: int

    @property
    def tours(self) -> int:
        return int(self.per_tour.shape[0])


def emqa_rmse(gt_tours: Sequence[np.ndarray], est_tours: Sequence[np.ndarray]) -> EmqaRmse:
    """Per-axis RMSE between ground-truth and estimated SE(2) poses, EMQA protocol.

    Per tour, per step the squared error of x, z and the wrapped heading; per tour RMSE =
    sqrt(mean over steps); the result is the mean of the per-tour RMSEs (EMQA supplementary, section 6;
    from the authors' evaluation script).

    Args:
        gt_tours: ``T`` arrays ``(N_k, 3)`` of ground-truth poses ``(x, z, yaw)``.
        est_tours: ``T`` arrays of the same shapes, the estimates.
    """
    if len(gt_tours) == 0 or len(gt_tours) != len(est_tours):
        raise MetricsError(f"need the same non-zero number of GT and estimated tours. Got {len(gt_tours)} and {len(est_tours)}")
    per_tour = []
    steps = 0
    for k, (gt, est) in enumerate(zip(gt_tours, est_tours)):
        g, e = np.asarray(gt, dtype=np.float64), np.asarray(est, dtype=np.float64)
        if g.ndim != 2 or g.shape[1] != 3 or g.shape != e.shape or g.shape[0] == 0:
            raise MetricsError(f"tour {k}: GT and estimate must both be (N, 3) with N > 0. Got {g.shape} and {e.shape}")
        err = e - g
        err[:, 2] = wrap_angle(err[:, 2])
        per_tour.append(np.sqrt(np.mean(err * err, axis=0)))
        steps += g.shape[0]
    per = np.stack(per_tour)
    mean = per.mean(axis=0)
    return EmqaRmse(float(mean[0]), float(mean[1]), float(mean[2]), per, steps)


# --------------------------------------------------------------------------------------------
# Map metrics
# --------------------------------------------------------------------------------------------


def confusion_matrix(pred: np.ndarray, gt: np.ndarray, num_classes: int, *, mask: np.ndarray | None = None) -> np.ndarray:
    """``(K, K)`` int64 counts, row = GT class, column = predicted class, over the cells of ``mask``
    (SMNet: the observed cells). Pool houses by summing their matrices."""
    p, g = np.asarray(pred), np.asarray(gt)
    if p.shape != g.shape or (mask is not None and np.asarray(mask).shape != g.shape):
        raise MetricsError(f"prediction, GT and mask must have one shape. Got {p.shape}, {g.shape}"
                           f"{'' if mask is None else ', ' + str(np.asarray(mask).shape)}")
    if mask is not None:
        m = np.asarray(mask, dtype=bool)
        p, g = p[m], g[m]
    p, g = p.reshape(-1).astype(np.int64), g.reshape(-1).astype(np.int64)
    if p.size and (min(p.min(), g.min()) < 0 or max(p.max(), g.max()) >= num_classes):
        raise MetricsError(f"labels must lie in [0, {num_classes})")
    return np.bincount(g * num_classes + p, minlength=num_classes * num_classes).reshape(num_classes, num_classes)


@dataclass(frozen=True)
class SegmentationScores:
    """From one (pooled) confusion matrix: per-class ``iou``, ``recall``, ``precision`` (nan where
    undefined), their nanmeans over the classes (void included, as SMNet's ``IoU(13)``) and the
    overall accuracy ``acc``."""

    iou: np.ndarray
    recall: np.ndarray
    precision: np.ndarray
    miou: float
    mrecall: float
    mprecision: float
    acc: float


def segmentation_scores(conf: np.ndarray) -> SegmentationScores:
    """IoU = TP / (TP + FP + FN), recall = TP / (TP + FN), precision = TP / (TP + FP) per class;
    accuracy = trace / total (SMNet ``metric/iou.py``)."""
    c = np.asarray(conf, dtype=np.float64)
    if c.ndim != 2 or c.shape[0] != c.shape[1]:
        raise MetricsError(f"a confusion matrix is (K, K). Got {c.shape}")
    tp = np.diag(c)
    fp, fn = c.sum(0) - tp, c.sum(1) - tp
    with np.errstate(divide="ignore", invalid="ignore"):
        iou, rec, prec = tp / (tp + fp + fn), tp / (tp + fn), tp / (tp + fp)
        acc = tp.sum() / c.sum()

    def nanmean(a: np.ndarray) -> float:
        return float(np.nanmean(a)) if np.isfinite(a).any() else float("nan")

    return SegmentationScores(iou, rec, prec, nanmean(iou), nanmean(rec), nanmean(prec), float(acc))


def _contour_points(mask: np.ndarray) -> np.ndarray:
    """``(N, 2)`` (x, y) of every point of every contour of a bool mask (OpenCV ``RETR_LIST``, ``CHAIN_APPROX_NONE``)."""
    import cv2

    contours, _ = cv2.findContours(np.ascontiguousarray(mask, dtype=np.uint8), cv2.RETR_LIST, cv2.CHAIN_APPROX_NONE)
    if not contours:
        return np.zeros((0, 2), dtype=np.int64)
    return np.concatenate([c.reshape(-1, 2) for c in contours]).astype(np.int64)


def _matched(points: np.ndarray, others: np.ndarray, threshold: float) -> int:
    """How many of ``points`` lie closer than ``threshold`` (strictly) to some point of ``others``."""
    if len(points) == 0 or len(others) == 0:
        return 0
    from scipy.spatial import cKDTree

    d, _ = cKDTree(others).query(points, k=1)
    return int(np.count_nonzero(d < threshold))


def boundary_counts(pred: np.ndarray, gt: np.ndarray, num_classes: int, *, mask: np.ndarray | None = None,
                    threshold: float = 3.0) -> np.ndarray:
    """Boundary-F1 counts of one map, ``(4, K - 1)`` for classes 1..K-1: precision numerator and
    denominator, recall numerator and denominator (SMNet ``eval/bfscore.py``: both maps multiplied by
    the observed mask; contours of each class's cells; a predicted contour point is precise when a GT
    contour point lies closer than ``threshold`` cells, and a GT point is recalled likewise). Pool
    houses by summing the counts, then :func:`boundary_f1`."""
    p, g = np.asarray(pred), np.asarray(gt)
    if p.shape != g.shape or p.ndim != 2:
        raise MetricsError(f"prediction and GT must be (rows, cols) maps of one shape. Got {p.shape} and {g.shape}")
    if mask is not None:
        m = np.asarray(mask, dtype=bool)
        p, g = np.where(m, p, 0), np.where(m, g, 0)
    out = np.zeros((4, num_classes - 1), dtype=np.int64)
    for k in range(1, num_classes):
        cp, cg = _contour_points(p == k), _contour_points(g == k)
        out[:, k - 1] = (_matched(cp, cg, threshold), len(cp), _matched(cg, cp, threshold), len(cg))
    return out


def boundary_f1(counts: np.ndarray) -> tuple[np.ndarray, float]:
    """Per-class boundary F1 ``2 P R / (P + R)`` from pooled :func:`boundary_counts`, and its nanmean."""
    c = np.asarray(counts, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        prec, rec = c[0] / c[1], c[2] / c[3]
        f1 = 2 * prec * rec / (prec + rec)
    return f1, float(np.nanmean(f1)) if np.isfinite(f1).any() else float("nan")


def average_precision(scores: np.ndarray, gt: np.ndarray) -> float:
    """Average precision of ranking the cells by ``scores`` against the bool ``gt`` (nan if it has no
    positive): ``sum_n (R_n - R_(n-1)) P_n`` over the distinct scores from high to low, with ``P_n`` and
    ``R_n`` the precision and recall of keeping the cells scoring at least the n-th (not interpolated;
    the definition of scikit-learn's ``average_precision_score``). Threshold-free: a model whose
    probabilities never reach 0.5 still shows what it ranks first."""
    sc, g = np.asarray(scores, dtype=np.float64).ravel(), np.asarray(gt, dtype=bool).ravel()
    if sc.shape != g.shape:
        raise MetricsError(f"scores {np.shape(scores)} and GT {np.shape(gt)} differ in shape")
    if not np.isfinite(sc).all():
        raise MetricsError("the scores must be finite")
    positives = int(np.count_nonzero(g))
    if positives == 0:
        return float("nan")
    order = np.argsort(-sc, kind="stable")
    sc, g = sc[order], g[order]
    last = np.r_[np.nonzero(np.diff(sc))[0], sc.size - 1]  # the last cell of each distinct score
    tp = np.cumsum(g)[last]
    precision, recall = tp / (last + 1), tp / positives
    return float(np.sum(np.diff(np.r_[0.0, recall]) * precision))


@dataclass(frozen=True)
class AnswerScores:
    """Answer-map scores: per question ``iou``, ``recall``, ``precision`` (nan where undefined) and
    their means; ``pooled_*`` from the summed TP / FP / FN over all questions. With ``with_ap``,
    also the per-question :func:`average_precision` ``ap``, its mean, and ``pooled_ap`` over the
    cells of every question together (otherwise None / nan)."""

    iou: np.ndarray
    recall: np.ndarray
    precision: np.ndarray
    mean_iou: float
    mean_recall: float
    mean_precision: float
    pooled_iou: float
    pooled_recall: float
    pooled_precision: float
    ap: np.ndarray | None = None
    mean_ap: float = float("nan")
    pooled_ap: float = float("nan")


def answer_scores(preds: Sequence[np.ndarray], gts: Sequence[np.ndarray], *, threshold: float = 0.5,
                  with_ap: bool = False) -> AnswerScores:
    """IoU, recall and precision of answer maps (EMQA): ``pred >= threshold`` against the GT bool map.

    A question whose prediction and GT are both empty has IoU nan (excluded from the means), as has
    the precision of an empty prediction and the recall of an empty GT.
    """
    if len(preds) != len(gts) or not len(preds):
        raise MetricsError(f"need the same non-zero number of predicted and GT answer maps. Got {len(preds)} and {len(gts)}")
    rows = []
    for k, (p, g) in enumerate(zip(preds, gts)):
        p, g = np.asarray(p), np.asarray(g, dtype=bool)
        if p.shape != g.shape:
            raise MetricsError(f"question {k}: prediction {p.shape} and GT {g.shape} differ in shape")
        pb = p >= threshold if p.dtype != bool else p
        tp = int(np.count_nonzero(pb & g))
        rows.append((tp, int(np.count_nonzero(pb & ~g)), int(np.count_nonzero(~pb & g))))
    tp, fp, fn = (np.array(v, dtype=np.float64) for v in zip(*rows))
    with np.errstate(divide="ignore", invalid="ignore"):
        iou, rec, prec = tp / (tp + fp + fn), tp / (tp + fn), tp / (tp + fp)
    T, F, N = tp.sum(), fp.sum(), fn.sum()

    def ratio(a: float, b: float) -> float:
        return float(a / b) if b > 0 else float("nan")

    def nanmean(a: np.ndarray) -> float:
        return float(np.nanmean(a)) if np.isfinite(a).any() else float("nan")

    ap = {}
    if with_ap:
        per = np.array([average_precision(p, g) for p, g in zip(preds, gts)])
        pooled = average_precision(np.concatenate([np.asarray(p, np.float64).ravel() for p in preds]),
                                   np.concatenate([np.asarray(g, bool).ravel() for g in gts]))
        ap = {"ap": per, "mean_ap": nanmean(per), "pooled_ap": pooled}
    return AnswerScores(iou, rec, prec, nanmean(iou), nanmean(rec), nanmean(prec),
                        ratio(T, T + F + N), ratio(T, T + N), ratio(T, T + F), **ap)

"""Map metrics (posenoise.metrics): confusion matrix, SMNet's IoU / accuracy / boundary F1, EMQA's
answer-map IoU / recall / precision, against hand computations and brute force."""

from __future__ import annotations

import numpy as np
import pytest

from posenoise.metrics import (MetricsError, answer_scores, average_precision, boundary_counts, boundary_f1,
                               confusion_matrix, segmentation_scores)


def test_confusion_matrix_counts_masked_cells_by_gt_row_and_predicted_column():
    rng = np.random.default_rng(0)
    gt, pred = rng.integers(0, 4, (30, 20)), rng.integers(0, 4, (30, 20))
    mask = rng.random((30, 20)) < 0.6
    conf = confusion_matrix(pred, gt, 4, mask=mask)
    ref = np.zeros((4, 4), int)
    for g, p in zip(gt[mask], pred[mask]):
        ref[g, p] += 1
    np.testing.assert_array_equal(conf, ref)
    assert conf.sum() == mask.sum()


def test_segmentation_scores_by_hand():
    conf = np.array([[2, 1, 0], [0, 3, 0], [0, 0, 0]])  # class 2 never appears
    s = segmentation_scores(conf)
    np.testing.assert_allclose(s.iou[:2], [2 / 3, 3 / 4])
    assert np.isnan(s.iou[2])
    assert s.miou == pytest.approx((2 / 3 + 3 / 4) / 2)
    np.testing.assert_allclose(s.recall[:2], [2 / 3, 1.0])
    np.testing.assert_allclose(s.precision[:2], [1.0, 3 / 4])
    assert s.acc == pytest.approx(5 / 6)


def _brute_bf(pred, gt, k, thr=3.0):
    from posenoise.metrics import _contour_points

    cp, cg = _contour_points(pred == k), _contour_points(gt == k)
    d = np.sqrt(((cp[:, None, :] - cg[None, :, :]) ** 2).sum(-1))
    return (d.min(1) < thr).sum(), len(cp), (d.min(0) < thr).sum(), len(cg)


def test_boundary_f1_perfect_shifted_and_far():
    gt = np.zeros((40, 40), np.int64)
    gt[10:20, 10:20] = 1
    counts = boundary_counts(gt, gt, 3)
    f1, mean = boundary_f1(counts)
    assert f1[0] == 1.0 and np.isnan(f1[1]) and mean == 1.0  # class 2 absent from both: nan, not 0
    near = np.roll(gt, 2, axis=1)  # contours 2 cells apart: within the 3-cell tolerance
    assert boundary_f1(boundary_counts(near, gt, 3))[0][0] == 1.0
    far = np.roll(gt, 8, axis=0)
    c = boundary_counts(far, gt, 3)
    np.testing.assert_array_equal(c[:, 0], _brute_bf(far, gt, 1))
    assert 0 < boundary_f1(c)[0][0] < 0.5
    # the mask zeroes both maps outside the observed cells
    mask = np.zeros_like(gt, bool)
    assert boundary_counts(gt, gt, 3, mask=mask).sum() == 0


def test_boundary_counts_match_brute_force_on_random_blobs():
    rng = np.random.default_rng(1)
    gt = np.kron(rng.integers(0, 3, (8, 8)), np.ones((4, 4), int))
    pred = np.where(rng.random(gt.shape) < 0.1, rng.integers(0, 3, gt.shape), gt)
    c = boundary_counts(pred, gt, 3)
    for k in (1, 2):
        np.testing.assert_array_equal(c[:, k - 1], _brute_bf(pred, gt, k))


def test_answer_scores_by_hand_and_pooled():
    gt1 = np.array([[1, 1, 0, 0]], bool)
    p1 = np.array([[0.9, 0.2, 0.7, 0.1]])  # TP 1, FP 1, FN 1
    gt2 = np.array([[1, 0, 0, 0]], bool)
    p2 = np.array([[0.6, 0.0, 0.0, 0.0]])  # TP 1
    s = answer_scores([p1, p2], [gt1, gt2])
    np.testing.assert_allclose(s.iou, [1 / 3, 1.0])
    np.testing.assert_allclose(s.recall, [0.5, 1.0])
    np.testing.assert_allclose(s.precision, [0.5, 1.0])
    assert s.mean_iou == pytest.approx(2 / 3)
    assert s.pooled_iou == pytest.approx(2 / 4) and s.pooled_recall == pytest.approx(2 / 3)
    assert s.pooled_precision == pytest.approx(2 / 3)
    empty = answer_scores([np.zeros((1, 4))], [np.zeros((1, 4), bool)])
    assert np.isnan(empty.iou[0]) and np.isnan(empty.mean_iou)


def _ap_by_rank(scores: np.ndarray, gt: np.ndarray) -> float:
    # the rank form of AP for distinct scores: the mean, over the positives, of the precision at each one's rank
    g = gt.ravel()[np.argsort(-scores.ravel())]
    ranks = np.nonzero(g)[0] + 1
    return float(np.mean(np.arange(1, len(ranks) + 1) / ranks))


def test_average_precision_by_hand_by_rank_and_with_ties():
    # p1's ranking: 0.9 (pos), 0.7 (neg), 0.2 (pos), 0.1: AP = (1/1 + 2/3) / 2
    gt1, p1 = np.array([[1, 1, 0, 0]], bool), np.array([[0.9, 0.2, 0.7, 0.1]])
    assert average_precision(p1, gt1) == pytest.approx((1 + 2 / 3) / 2)
    rng = np.random.default_rng(7)
    for _ in range(20):
        sc, g = rng.random((6, 9)), rng.random((6, 9)) < 0.3
        if g.any():
            assert average_precision(sc, g) == pytest.approx(_ap_by_rank(sc, g), abs=1e-12)
    # below 0.5 everywhere: IoU sees nothing, AP sees a perfect ranking
    low = np.where(gt1, 0.3, 0.1)
    assert answer_scores([low], [gt1]).mean_iou == 0.0
    assert answer_scores([low], [gt1], with_ap=True).mean_ap == 1.0
    # ties form one threshold: a constant score has the prevalence as its AP; a bool map P * R + (1 - R) * prevalence
    assert average_precision(np.full((2, 5), 0.4), np.eye(2, 5, dtype=bool)) == pytest.approx(0.2)
    pred = np.array([1, 1, 0, 0, 0, 0, 0, 0], bool)
    gt = np.array([1, 0, 1, 0, 0, 0, 0, 0], bool)
    assert average_precision(pred, gt) == pytest.approx(0.5 * 0.5 + 0.5 * 2 / 8)
    assert np.isnan(average_precision(np.zeros(3), np.zeros(3, bool)))
    # pooled: every question's cells ranked together
    s = answer_scores([p1, low], [gt1, gt1], with_ap=True)
    both = average_precision(np.concatenate([p1.ravel(), low.ravel()]), np.concatenate([gt1.ravel(), gt1.ravel()]))
    assert s.pooled_ap == pytest.approx(both) and s.mean_ap == pytest.approx(((1 + 2 / 3) / 2 + 1) / 2)
    assert answer_scores([p1], [gt1]).ap is None  # only when asked
    with pytest.raises(MetricsError, match="finite"):
        average_precision(np.array([np.nan, 1.0]), np.array([True, False]))


def test_map_metric_errors():
    with pytest.raises(MetricsError, match="one shape"):
        confusion_matrix(np.zeros((2, 2), int), np.zeros((2, 3), int), 3)
    with pytest.raises(MetricsError, match=r"\[0, 3\)"):
        confusion_matrix(np.full((2, 2), 3), np.zeros((2, 2), int), 3)
    with pytest.raises(MetricsError, match="differ in shape"):
        answer_scores([np.zeros((2, 2))], [np.zeros((2, 3), bool)])

"""Map metrics (posenoise.metrics): confusion matrix, SMNet's IoU / accuracy / boundary F1, EMQA's
answer-map IoU / recall / precision, against hand computations and brute force."""

from __future__ import annotations

import numpy as np
import pytest

from posenoise.metrics import (MetricsError, answer_scores, boundary_counts, boundary_f1, confusion_matrix,
                               segmentation_scores)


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


def test_map_metric_errors():
    with pytest.raises(MetricsError, match="one shape"):
        confusion_matrix(np.zeros((2, 2), int), np.zeros((2, 3), int), 3)
    with pytest.raises(MetricsError, match=r"\[0, 3\)"):
        confusion_matrix(np.full((2, 2), 3), np.zeros((2, 2), int), 3)
    with pytest.raises(MetricsError, match="differ in shape"):
        answer_scores([np.zeros((2, 2))], [np.zeros((2, 3), bool)])

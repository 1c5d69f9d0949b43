"""Occupancy metrics: exact AP on hand-computed cases, IoU at a threshold, thresholds chosen on train."""
import numpy as np
import pytest

from vlp.eval.occupancy import average_precision, best_thresholds, iou_at, occupancy_metrics


def test_average_precision_matches_hand_computed_values():
    # scores 0.9 (pos), 0.8 (neg), 0.7 (pos), 0.1 (neg): P@R=0.5 is 1, P@R=1 is 2/3 -> AP = 0.5*1 + 0.5*2/3
    assert average_precision([0.9, 0.8, 0.7, 0.1], [1, 0, 1, 0]) == pytest.approx(0.5 + 1 / 3)
    assert average_precision([0.9, 0.8, 0.7], [1, 1, 0]) == pytest.approx(1.0)  # a perfect ranking
    # a tie between a positive and a negative at the top counts as one threshold: P = 1/2 at R = 1
    assert average_precision([0.5, 0.5], [1, 0]) == pytest.approx(0.5)
    assert np.isnan(average_precision([0.3, 0.2], [0, 0]))


def test_iou_at_a_threshold_and_the_train_chosen_threshold():
    rng = np.random.default_rng(0)
    gt = rng.random((20, 2, 8, 8)) < 0.1
    # class 0: a calibrated-looking head; class 1: positives score ~0.3, negatives ~0.1 (uncalibrated)
    prob = np.where(gt, 0.8, 0.2).astype(np.float32)
    prob[:, 1] = np.where(gt[:, 1], 0.3, 0.1)
    iou = iou_at(prob, gt, [0.5, 0.5])
    assert iou[0] == pytest.approx(1.0) and iou[1] == pytest.approx(0.0)  # at 0.5, class 1 predicts nothing
    thr = best_thresholds(prob, gt)
    assert 0.2 <= thr[0] < 0.8 and 0.1 <= thr[1] < 0.3
    m = occupancy_metrics(prob, gt, ("vehicle", "pedestrian"), thr)
    assert m["pedestrian"]["iou@0.5"] == 0.0 and m["pedestrian"]["iou@best"] == pytest.approx(1.0)
    assert m["pedestrian"]["ap"] == pytest.approx(1.0) and m["mean"]["iou@best"] == pytest.approx(1.0)


def test_the_table_shows_a_class_without_positives_as_a_dash_also_after_json():
    import json

    from vlp.eval.occupancy import format_occupancy

    gt = np.zeros((2, 2, 4, 4), bool)
    gt[:, 0, :2] = True  # class 1 has no positive cell: AP and IoU are NaN
    m = occupancy_metrics(np.full(gt.shape, 0.7, np.float32), gt, ("vehicle", "pedestrian"))
    cleaned = json.loads(json.dumps(m).replace("NaN", "null"))  # as vlp.eval.evaluate.public writes it
    for occ in (m, cleaned):
        row = format_occupancy([("run", occ)]).splitlines()[2]
        assert row.split()[-1] == "-" and "0.500@0.50/" in row.split()[1]

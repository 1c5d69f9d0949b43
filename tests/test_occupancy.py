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


# ----------------------------------------------------------------------------- issue 19: visible agents, prior, detection


def _grid():
    from vlp.core.grid import BEVGrid

    return BEVGrid(x_range=(-6.0, 6.0), y_range=(-6.0, 6.0), bev_h=12, bev_w=12)  # 1 m cells


def _agents(rows):
    """rows: (sample, label, x, y, l, w, lidar points, radar points)."""
    cols = ("sample_token", "label", "x", "y", "l", "w", "num_lidar_pts", "num_radar_pts")
    out = {c: np.array([r[i] for r in rows]) for i, c in enumerate(cols)}
    out["yaw"] = np.zeros(len(rows))
    return out


def test_visible_agents_are_the_ones_a_sensor_saw_and_unseen_ones_are_ignored():
    from vlp.core.contracts import in_range, visible
    from vlp.eval.occupancy import agent_occupancy, occupancy_metrics

    assert visible([0, 1, 3]).tolist() == [False, True, True]
    assert in_range([0, 0], [0, 0], [0, 2]).tolist() == [False, True]  # ALP's agents: the same rule
    ag = _agents([("s", "car", 2.0, 2.0, 2.0, 2.0, 3, 0), ("s", "car", -2.0, -2.0, 2.0, 2.0, 0, 0),
                  ("s", "pedestrian", 0.5, -3.5, 0.6, 0.6, 0, 1), ("s", "barrier", 0.5, 0.5, 1, 1, 9, 9)])
    occ = agent_occupancy(ag, ["s"], _grid())
    assert occ["visible"][0, 0].sum() == 4 and occ["hidden"][0, 0].sum() == 4  # 2 x 2 cells each
    assert occ["visible"][0, 1].sum() == 1 and not occ["hidden"][0, 1].any()  # the radar saw the pedestrian
    assert occ["centres"]["vehicle"][0].tolist() == [[2.0, 2.0]]
    # a model that also finds the unseen car loses nothing on the visible-agent metric, and one that
    # marks every agent's cells is perfect on it
    prob = (occ["visible"] | occ["hidden"]).astype(np.float32)
    m = occupancy_metrics(prob, occ["visible"], ("vehicle", "pedestrian"), ignore=occ["hidden"])
    assert m["vehicle"]["iou@0.5"] == 1.0 and m["vehicle"]["ap"] == 1.0
    plain = occupancy_metrics(prob, occ["visible"], ("vehicle", "pedestrian"))
    assert plain["vehicle"]["iou@0.5"] == 0.5


def test_the_location_prior_is_each_cells_train_frequency():
    from vlp.eval.occupancy import location_prior

    gt = np.zeros((4, 2, 3, 3), bool)
    gt[:3, 0, 1, 1] = True
    gt[0, 1, 0, 0] = True
    p = location_prior(gt)
    assert p[0, 1, 1] == 0.75 and p[1, 0, 0] == 0.25 and p.sum() == 1.0


def test_centre_distance_ap_matches_occupancy_peaks_to_visible_centres():
    """Two GT cars; the occupancy peaks at the cell centre 0.5, 0.5 from the first (0.71 m off) with 0.9 and at
    the second's cell (0.0 m off) with 0.6; a spurious peak far away with 0.8. At 0.5 m only the second matches
    (ranked third: AP = 0.5 * 1/3); at 1 m and 2 m both (AP = 0.5 * 1 + 0.5 * 2/3)."""
    from vlp.eval.occupancy import centre_distance_ap

    g = _grid()
    prob = np.zeros((1, 12, 12), np.float32)
    prob[0, 8, 8] = 0.9   # cell centre (2.5, 2.5); GT at (2.0, 2.0)
    prob[0, 3, 3] = 0.6   # cell centre (-2.5, -2.5); GT there
    prob[0, 0, 11] = 0.8  # (-5.5, 5.5): nothing there
    ap = centre_distance_ap(prob, [np.array([[2.0, 2.0], [-2.5, -2.5]])], g)
    assert ap["ap@0.5m"] == pytest.approx(0.5 / 3)
    assert ap["ap@1m"] == pytest.approx(0.5 + 0.5 * 2 / 3) and ap["ap@2m"] == ap["ap@1m"]
    assert ap["n_gt"] == 2 and ap["n_detections"] == 3

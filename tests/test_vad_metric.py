"""`--protocol vad`: VAD's metric_stp3 reproduced, checked on fixed cases with hand-computed answers,
and set beside our default (symmetric) rule on the cases where the two differ."""
from __future__ import annotations

import math

import numpy as np
import pytest

from vlp.eval import vad_metric as V
from vlp.eval.metrics import CollisionConfig, obstacles_from_agents, planning_from_arrays, planning_metrics

LX = V.VADConfig().lidar_x  # 0.943713 m


def agents(*rows):
    """Agents table columns; each row (category, label, x, y, l, w), static for 6 steps, 10 lidar points."""
    n = len(rows)
    return {"sample_token": np.array(["s0"] * n, dtype=object), "category": np.array([r[0] for r in rows], object),
            "label": np.array([r[1] for r in rows], object), "num_lidar_pts": np.full(n, 10),
            "x": np.array([r[2] for r in rows], float), "y": np.array([r[3] for r in rows], float),
            "l": np.array([r[4] for r in rows], float), "w": np.array([r[5] for r in rows], float),
            "fut_traj": np.array([[[r[2], r[3]]] * 6 for r in rows], float).reshape(n, 6, 2),
            "fut_yaw": np.zeros((n, 6)), "fut_mask": np.ones((n, 6), bool)}


STILL = np.zeros((1, 6, 2))  # the prediction: standing still
ASIDE = np.tile([[0.0, -3.0]], (1, 6, 1))  # the GT: 3 m to the right (collides with nothing below)
MASK = np.ones((1, 6), bool)


def both(ag, pred=STILL, gt=ASIDE):
    """(default result, vad result) of the same prediction, GT and agents."""
    ours = planning_metrics(pred, gt, MASK, obstacles_from_agents(ag, ["s0"]), "stp3", CollisionConfig())
    arr = V.vad_planning_arrays(pred, gt, MASK, ag, ["s0"])
    return ours, planning_from_arrays(arr["l2"], arr["pred_col"], arr["gt_col"], MASK, "stp3")


def test_vad_footprint_is_32_cells_reaching_0_5_m_further_left_than_right():
    # evaluate_single_coll: polygon rows (x_len + 49.75) / 0.5 in (96.42, 104.58) -> 97..104, cols
    # (+-0.925 + 49.75) / 0.5 in (97.65, 101.35) -> 98..101: 8 x 4 = 32 (VAD's "(n_future, 32, 2)").
    rc = V.footprint_offsets()
    assert len(rc) == 32 and (rc[:, 0].min(), rc[:, 0].max(), rc[:, 1].min(), rc[:, 1].max()) == (97, 104, 98, 101)
    r, c = V.footprint_cells(np.zeros((1, 1, 2), np.float32))  # at the lidar origin: r = int(200 - rr)
    assert (r.min(), r.max(), c.min(), c.max()) == (96, 103, 98, 101)
    # obstacle pixel k <-> lidar metres 0.5 k - 50 (fillPoly vertices at round((v + 50) / 0.5)): the footprint
    # tests lidar x in [-1.0, 0.5] (left 1.0 m, right 0.5 m of the true +-0.925) and y in [-1.5, 2.0] (true -1.54 .. 2.54)
    xs, ys = 0.5 * np.unique(c) - 50, 50 - 0.5 * np.unique(r)
    assert (xs.min(), xs.max(), ys.min(), ys.max()) == (-1.0, 0.5, -1.5, 2.0)


def test_fill_poly_draws_opencv_edges_and_scanlines_on_a_hand_traced_triangle():
    # Line (0,0)->(6,2), 8-connected Bresenham: (0,0) (1,0) (2,1) (3,1) (4,1) (5,2) (6,2); the bottom edge
    # row 2 x 0..6; the left edge x = 0; scanline row 1 between x = 0 and 3 (ceil .. floor): 0..3.
    rows, cols = V.fill_poly(np.array([[0, 0], [6, 2], [0, 2]]), 10, 10)
    got = sorted(zip(rows.tolist(), cols.tolist()))
    assert got == sorted([(0, 0), (0, 1)] + [(1, x) for x in range(5)] + [(2, x) for x in range(7)])
    # scanline ends round half up (opencv 4.8): quad (77,69) (70,71) (71,73) (78,71), row 70 spans x 73.5 .. 77.5
    # -> 74..78; the edges add (72,70) .. (75,70) and (77,70) but not (78,70): that pixel is the rounding's
    rows, cols = V.fill_poly(np.array([[77, 69], [70, 71], [71, 73], [78, 71]]), 200, 200)
    assert sorted(c for r, c in zip(rows, cols) if r == 70) == [72, 73, 74, 75, 76, 77, 78]
    assert [p for p in V.line8((70, 71), (77, 69)) if p[1] == 70] == [(72, 70), (73, 70), (74, 70), (75, 70)]
    assert V.line8((77, 69), (78, 71)) == [(77, 69), (77, 70), (78, 71)]
    # a diamond: the digital diamond, 13 pixels; an axis-aligned rectangle includes its boundary
    assert len(V.fill_poly(np.array([[2, 0], [4, 2], [2, 4], [0, 2]]), 10, 10)[0]) == 13
    assert len(V.fill_poly(np.array([[0, 0], [4, 0], [4, 2], [0, 2]]), 10, 10)[0]) == 15


def test_obstacles_are_vads_category_indices_into_nuscenes_v1_order_by_name():
    from data.synth import CATEGORIES

    assert V.vad_category_index(["vehicle.car", "human.pedestrian.adult", "animal"]).tolist() == [8, 0, 7]
    assert list(CATEGORIES).index("vehicle.car") == 16  # our category.json is alphabetical: never its index
    from data.labels import CATEGORY_TO_DETECTION

    cats = list(V.NUSCENES_V1_CATEGORIES)
    ag = agents(*[(c, CATEGORY_TO_DETECTION.get(c, ""), 5.0, 0.0, 1.0, 1.0) for c in cats])
    kept = {c for c, k in zip(cats, V.vad_obstacle_rows(ag)) if k}
    assert kept == {"vehicle.car", "vehicle.construction", "vehicle.trailer", "human.pedestrian.police_officer",
                    "human.pedestrian.construction_worker", "movable_object.barrier", "movable_object.trafficcone"}


def test_vad_keeps_boxes_with_lidar_points_inside_its_lidar_window():
    ag = agents(("vehicle.car", "car", 30.0, 0.0, 4, 2),  # lidar y 29.06: in
                ("vehicle.car", "car", 31.0, 0.0, 4, 2),  # lidar y 30.06: out (|y| < 30)
                ("vehicle.car", "car", 5.0, 14.9, 4, 2),  # lidar x -14.9: in
                ("vehicle.car", "car", 5.0, -15.1, 4, 2),  # lidar x 15.1: out (|x| < 15)
                ("vehicle.car", "car", 5.0, 0.0, 4, 2))
    ag["num_lidar_pts"][4] = 0  # no lidar point: out
    assert V.vad_obstacle_rows(ag).tolist() == [True, False, True, False, False]


def test_a_car_just_left_of_the_ego_collides_in_vad_not_in_the_default():
    """Car 4.0 x 1.8 m, centre 2.1 m left, level with the footprint: 0.275 m clear of it.

    Default: footprint |y| <= 0.925, car y in [1.2, 3.0]: no cell in both -> 0 %. VAD: the car's pixels
    cover lidar x in [-3.0, -1.2] -> cols round(94) .. round(97.6) = 94..98 and lidar y in [-1.50, 2.50] ->
    rows 95..103; the footprint has col 98 (lidar x -1.0), rows 96..103: every step collides -> 100 %.
    Mirrored to the right (cols 102..106) neither collides: VAD's footprint is not symmetric."""
    ours, vad = both(agents(("vehicle.car", "car", 1.44, 2.1, 4.0, 1.8)))
    assert ours["col"] == {"1s": 0.0, "2s": 0.0, "3s": 0.0, "avg": 0.0}
    assert vad["col"] == {"1s": 100.0, "2s": 100.0, "3s": 100.0, "avg": 100.0}
    ours_r, vad_r = both(agents(("vehicle.car", "car", 1.44, -2.1, 4.0, 1.8)), gt=-ASIDE)
    assert ours_r["col"]["avg"] == 0.0 and vad_r["col"]["avg"] == 0.0


def test_an_adult_pedestrian_ahead_collides_in_the_default_and_not_in_vad():
    """An adult (v1.0 index 0, not in VAD's lists) and a truck (13) inside the footprint: VAD never sees them."""
    for cat, label in (("human.pedestrian.adult", "pedestrian"), ("vehicle.truck", "truck")):
        ours, vad = both(agents((cat, label, 2.0, 0.0, 0.6, 0.6)))
        assert ours["col"]["avg"] == 100.0 and vad["col"]["avg"] == 0.0
    ours, vad = both(agents(("vehicle.car", "car", 2.0, 0.0, 0.6, 0.6)))  # a car there: both
    assert ours["col"]["avg"] == 100.0 and vad["col"]["avg"] == 100.0


def test_vad_l2_is_between_lidar_positions_moved_along_the_heading():
    # standing still vs 3 m to the right: the GT's heading is -90 deg (its first step), so its lidar sits at
    # (0, -3 - 0.9437) and the prediction's (heading 0) at (0.9437, 0): L2 = hypot(0.9437, 3.9437) vs 3.0
    ours, vad = both(agents())
    assert ours["L2"]["avg"] == pytest.approx(3.0)
    assert vad["L2"]["avg"] == pytest.approx(math.hypot(LX, 3 + LX), abs=1e-5)
    # a GT that turns 45 deg at its last step: only step 6 differs
    pred = np.array([[[2.0 * k, 0.0] for k in range(1, 7)]])
    gt = pred.copy()
    gt[0, 5] = [11.0, 1.0]
    ours, vad = both(agents(), pred=pred, gt=gt)
    h = LX / math.sqrt(2)
    assert ours["per_step"]["L2"][5] == pytest.approx(math.sqrt(2))
    assert vad["per_step"]["L2"][5] == pytest.approx(math.hypot(12 + LX - (11 + h), 1 + h), abs=1e-5)
    assert vad["per_step"]["L2"][:5] == pytest.approx([0.0] * 5, abs=1e-6)


def test_off_grid_footprint_cells_fold_onto_the_border_as_vad_clips_them():
    r, c = V.footprint_cells(np.array([[[-60.0, 0.0]]], np.float32))  # 60 m to the left of the grid
    assert (c == 0).all() and set(r.ravel().tolist()) == set(range(96, 104))


def test_fill_poly_matches_opencv_pixel_for_pixel_where_cv2_is_installed():
    """Not a dependency: runs where opencv-python is installed (checked with 4.8.1: no difference)."""
    cv2 = pytest.importorskip("cv2")
    rng = np.random.default_rng(0)
    for _ in range(2000):
        poly = V.obstacle_polygon(*rng.uniform(-20, 20, 2), rng.uniform(-np.pi, np.pi), rng.uniform(0.2, 12),
                                  rng.uniform(0.2, 3))
        img = np.zeros((200, 200))
        cv2.fillPoly(img, [poly], 1.0)
        rows, cols = V.fill_poly(poly, 200, 200)
        assert set(zip(*np.nonzero(img))) == set(zip(rows.tolist(), cols.tolist())), poly.tolist()


def _fuzz(seed: int, n_cases: int) -> tuple[int, int, int]:
    """Random ego futures and agents (sizes 0.3-13 m, moving and turning, cut-short futures, VAD-selected and
    unselected categories, with and without lidar points) through `vad_planning_arrays` and through
    tests/vad_literal.py (a line-by-line second reading of VAD's PlanningMetric on the inputs VAD's converter and
    test pipeline would build: lidar-frame boxes in SECOND yaw, future offsets and yaw deltas, category index).
    -> (differing indicators, indicators, collisions)."""
    from vad_literal import PM
    from vlp.eval.vad_metric import NUSCENES_V1_CATEGORIES, VADConfig, ego_to_lidar, lidar_positions, vad_planning_arrays

    CATS = ["vehicle.car", "human.pedestrian.police_officer", "vehicle.construction", "movable_object.barrier",
            "vehicle.truck", "movable_object.trafficcone", "vehicle.trailer", "human.pedestrian.adult"]
    LABEL = {"vehicle.car": "car", "human.pedestrian.police_officer": "pedestrian", "vehicle.construction": "construction_vehicle",
             "movable_object.barrier": "barrier", "vehicle.truck": "truck", "movable_object.trafficcone": "traffic_cone",
             "vehicle.trailer": "trailer", "human.pedestrian.adult": "pedestrian"}
    rng = np.random.default_rng(seed)
    pm = PM(); cfg = VADConfig()
    n_diff, n_ind, n_col = 0, 0, 0
    for case in range(n_cases):
        # ego GT: speed, yaw rate; pred: GT + noise
        v = rng.uniform(0, 12); w = rng.uniform(-0.4, 0.4)
        t = 0.5 * np.arange(1, 7); th = w * t
        gt = np.stack([np.where(abs(w) < 1e-6, v * t, v * np.sin(th) / (w + 1e-12)), np.where(abs(w) < 1e-6, 0, v * (1 - np.cos(th)) / (w + 1e-12))], -1)
        pred = gt + rng.normal(0, 1.0, gt.shape).cumsum(0) * 0.5
        A = rng.integers(3, 15)
        cat = rng.choice(CATS, A)
        # agents around the ego path
        base = gt[rng.integers(0, 6, A)] + rng.normal(0, 3, (A, 2))
        yaw0 = rng.uniform(-np.pi, np.pi, A)
        l = rng.uniform(0.3, 13, A); wd = rng.uniform(0.3, 3.2, A)
        vel = rng.normal(0, 2, (A, 2)); yr = rng.normal(0, 0.2, A)
        fut = base[:, None] + vel[:, None] * t[None, :, None]
        fyaw = yaw0[:, None] + yr[:, None] * t[None]
        fmask = np.ones((A, 6), bool)
        cut = rng.integers(1, 7, A); fmask &= np.arange(6)[None] < cut[:, None]
        fut = np.where(fmask[..., None], fut, 0.0); fyaw = np.where(fmask, fyaw, 0.0)
        npts = rng.integers(0, 3, A)
        agents = {"sample_token": np.array(["s"] * A), "category": cat, "label": np.array([LABEL[c] for c in cat]),
                  "num_lidar_pts": npts, "x": base[:, 0], "y": base[:, 1], "l": l, "w": wd,
                  "fut_traj": fut.reshape(A, 12), "fut_yaw": fyaw, "fut_mask": fmask}
        mask = np.ones((1, 6), bool)
        ours = vad_planning_arrays(pred[None], gt[None], mask, agents, ["s"], cfg)
        # VAD's inputs, as its converter and test pipeline make them
        keep = (npts > 0)
        xl, yl = ego_to_lidar(base, cfg.lidar_x).T
        keep &= (xl.astype(np.float32) > -15) & (xl.astype(np.float32) < 15) & (yl.astype(np.float32) > -30) & (yl.astype(np.float32) < 30)
        idx = np.flatnonzero(keep)
        rot = yaw0 + np.pi / 2  # nuScenes yaw in the lidar frame
        boxes = np.zeros((len(idx), 9), np.float32)
        feats = np.zeros((1, len(idx), 34), np.float32)
        for j, a in enumerate(idx):
            boxes[j, :2] = [xl[a], yl[a]]; boxes[j, 3:6] = [wd[a], l[a], 1.5]; boxes[j, 6] = -rot[a] - np.pi / 2
            futl = ego_to_lidar(fut[a], cfg.lidar_x); yl_ = fyaw[a] + np.pi / 2
            prev_xy, prev_yaw = np.array([xl[a], yl[a]]), rot[a]
            for s in range(6):
                if not fmask[a, s]: break
                feats[0, j, 2 * s:2 * s + 2] = futl[s] - prev_xy; feats[0, j, 12 + s] = 1
                feats[0, j, 28 + s] = yl_[s] - prev_yaw
                prev_xy, prev_yaw = futl[s], yl_[s]
            feats[0, j, 27] = NUSCENES_V1_CATEGORIES.index(cat[a])
        seg, ped = pm.get_birds_eye_view_label(boxes, feats)
        occ = np.logical_or(seg, ped)
        pl, gl = lidar_positions(pred[None], cfg)[0], lidar_positions(gt[None], cfg)[0]
        pc = pm.evaluate_single_coll(pl, occ); gc = pm.evaluate_single_coll(gl, occ)
        d = (pc != ours["pred_col"][0]).sum() + (gc != ours["gt_col"][0]).sum()
        n_ind += 12
        n_diff += d
        n_col += int(pc.sum() + gc.sum())
    return n_diff, n_ind, n_col


def test_a_literal_second_reading_of_vads_code_agrees_on_random_cases():
    n_diff, n_ind, n_col = _fuzz(seed=11, n_cases=150)
    assert n_ind == 150 * 12 and n_col > 100  # the cases do collide, often
    assert n_diff == 0

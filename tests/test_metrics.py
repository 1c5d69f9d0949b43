"""Planning metrics (L2, collision under the ST-P3 / UniAD protocols) and BEV IoU on hand cases."""
from __future__ import annotations

import numpy as np
import pytest

from vlp.eval.metrics import (
    CollisionConfig,
    aggregate_planning,
    bev_iou,
    collisions,
    footprint_grid,
    is_obstacle,
    obstacles_from_agents,
    occupancy_grid,
    planning_metrics,
    trajectory_headings,
)

STRAIGHT_5MS = np.array([[[2.5 * (t + 1), 0.0] for t in range(6)]])  # (1, 6, 2): 5 m/s along x
STOPPED = np.zeros((1, 6, 2))
FULL = np.ones((1, 6), dtype=bool)


def agents_table(rows):
    """A tiny agents table as a mapping of arrays (the columns metrics read)."""
    return {
        "sample_token": np.array([r["sample_token"] for r in rows], dtype=object),
        "category": np.array([r.get("category", "vehicle.car") for r in rows], dtype=object),
        "l": np.array([r["l"] for r in rows], dtype=np.float32),
        "w": np.array([r["w"] for r in rows], dtype=np.float32),
        "fut_traj": np.array([r["fut_traj"] for r in rows], dtype=np.float32).reshape(len(rows), 6, 2),
        "fut_yaw": np.array([r.get("fut_yaw", [0.0] * 6) for r in rows], dtype=np.float32),
        "fut_mask": np.array([r.get("fut_mask", [True] * 6) for r in rows], dtype=bool),
    }


def parked(x, y, l=4.0, w=2.0, category="vehicle.car", token="s0", yaw=0.0):
    return {"sample_token": token, "category": category, "l": l, "w": w,
            "fut_traj": [[x, y]] * 6, "fut_yaw": [yaw] * 6}


def test_obstacles_are_vehicles_and_pedestrians_by_category_name():
    names = ["vehicle.car", "vehicle.truck", "vehicle.bicycle", "vehicle.motorcycle", "vehicle.emergency.police",
             "human.pedestrian.adult", "human.pedestrian.stroller",
             "movable_object.barrier", "movable_object.trafficcone", "animal", "static_object.bicycle_rack"]
    assert is_obstacle(names).tolist() == [True] * 7 + [False] * 4


def test_straight_trajectory_into_a_parked_car_collides_from_the_third_step():
    # Car: x in [10, 14], y in [-1, 1]. Footprint at waypoint x_w: x in [x_w - 0.602, x_w + 3.482]
    # (4.084 m long, centred 1.44 m ahead). It first reaches x = 10 at x_w = 7.5 (step 3, 1.5 s) and has
    # passed x = 14 at x_w = 15 (step 6).
    obs = obstacles_from_agents(agents_table([parked(12.0, 0.0)]), ["s0"])
    assert collisions(STRAIGHT_5MS, obs).tolist() == [[False, False, True, True, True, False]]


def test_trajectory_beside_the_parked_car_does_not_collide():
    beside = STRAIGHT_5MS + np.array([0.0, 3.5])  # footprint y in [2.575, 4.425], car y in [-1, 1]
    obs = obstacles_from_agents(agents_table([parked(12.0, 0.0)]), ["s0"])
    assert not collisions(beside, obs).any()
    # ... and a barrier or a box of another sample in the way is not an obstacle of this sample
    other = agents_table([parked(12.0, 0.0, category="movable_object.barrier"), parked(12.0, 0.0, token="s1")])
    assert not collisions(STRAIGHT_5MS, obstacles_from_agents(other, ["s0"])).any()


def test_obstacles_use_their_future_positions_and_mask_per_step():
    # A car crossing: at step 3 it sits right in front of the ego (x = 9.0); at other steps far to the left;
    # a masked step is not an obstacle.
    traj = [[9.0, 30.0]] * 6
    traj[2] = [9.0, 0.0]
    traj[3] = [11.5, 0.0]
    row = {"sample_token": "s0", "l": 4.0, "w": 2.0, "fut_traj": traj, "fut_mask": [1, 1, 1, 0, 1, 1]}
    obs = obstacles_from_agents(agents_table([row]), ["s0"])
    assert collisions(STRAIGHT_5MS, obs).tolist() == [[False, False, True, False, False, False]]


def test_footprint_is_centred_1_44_m_ahead_of_the_trajectory_point():
    # A pedestrian 3.4 m ahead of a stopped ego is inside the footprint (front edge at 1.44 + 2.042 = 3.482 m),
    # one 3.7 m ahead is not; one 0.5 m behind the rear axle is inside (rear edge at -0.602 m).
    for x, expected in ((3.4, True), (3.7, False), (-0.5, True), (-0.9, False)):
        obs = obstacles_from_agents(agents_table([parked(x, 0.0, l=0.3, w=0.3, category="human.pedestrian.adult")]), ["s0"])
        assert collisions(STOPPED, obs)[0, 0] == expected, x


def test_gt_trajectory_that_itself_collides_drops_those_steps():
    obs = obstacles_from_agents(agents_table([parked(12.0, 0.0)]), ["s0"])
    res = planning_metrics(STRAIGHT_5MS, STRAIGHT_5MS.copy(), FULL, obs)
    assert res["_arrays"]["pred_col"].sum() == 3 and res["_arrays"]["gt_col"].sum() == 3
    assert res["n_gt_collision_steps"] == 3
    assert res["col"] == {"1s": 0.0, "2s": 0.0, "3s": 0.0, "avg": 0.0}
    # the same prediction against a GT that stops: all three steps count
    res = planning_metrics(STRAIGHT_5MS, STOPPED, FULL, obs)
    assert res["n_gt_collision_steps"] == 0
    assert res["col"]["3s"] == pytest.approx(100 * 3 / 6)


def test_stp3_averages_over_the_horizon_uniad_takes_the_step():
    obs = obstacles_from_agents(agents_table([parked(12.0, 0.0)]), ["s0"])
    # L2 per step vs a stopped GT: 2.5, 5, ..., 15; collision per step: 0 0 1 1 1 0
    stp3 = planning_metrics(STRAIGHT_5MS, STOPPED, FULL, obs, protocol="stp3")
    assert stp3["L2"] == pytest.approx({"1s": 3.75, "2s": 6.25, "3s": 8.75, "avg": (3.75 + 6.25 + 8.75) / 3})
    assert stp3["col"] == pytest.approx({"1s": 0.0, "2s": 50.0, "3s": 50.0, "avg": 100 / 3})
    uniad = planning_metrics(STRAIGHT_5MS, STOPPED, FULL, obs, protocol="uniad")
    assert uniad["L2"] == pytest.approx({"1s": 5.0, "2s": 10.0, "3s": 15.0, "avg": 10.0})
    assert uniad["col"] == pytest.approx({"1s": 0.0, "2s": 100.0, "3s": 0.0, "avg": 100 / 3})
    assert stp3["per_step"]["col"] == pytest.approx([0, 0, 100, 100, 100, 0])


def test_samples_without_a_full_future_are_excluded_in_stp3_and_zero_filled_in_uniad():
    l2 = np.array([[1.0] * 6, [3.0] * 6])
    col = np.zeros((2, 6))
    mask = np.array([[1] * 6, [1, 1, 1, 1, 0, 0]], dtype=bool)
    stp3 = aggregate_planning(l2, col, mask, "stp3")
    assert (stp3["n_samples"], stp3["n_evaluated"], stp3["n_excluded"]) == (2, 1, 1)
    assert stp3["L2"]["3s"] == 1.0 and stp3["L2"]["1s"] == 1.0
    uniad = aggregate_planning(l2, col, mask, "uniad")
    assert uniad["n_excluded"] == 0 and uniad["n_masked_steps"] == 2
    assert uniad["L2"]["1s"] == pytest.approx((1 + 3) / 2)  # step 2 valid in both
    assert uniad["L2"]["3s"] == pytest.approx((1 + 0) / 2)  # step 6 masked in the second: contributes 0
    with pytest.raises(ValueError):
        aggregate_planning(l2, col, mask, "vad")


def test_rotating_the_footprint_by_the_heading_changes_a_constructed_case():
    # A left turn: from step 4 on the car heads +y. A 1 m box at (8, 5) at step 5 is hit by the
    # axis-aligned footprint (x in [4.4, 8.5]) but not by the rotated one (x in [4.1, 5.9]).
    turn = np.array([[[2, 0], [4, 0], [5, 1], [5, 3], [5, 5], [5, 7]]], dtype=float)
    heading = trajectory_headings(turn)
    assert heading[0, 3:] == pytest.approx([np.pi / 2] * 3)
    row = {"sample_token": "s0", "l": 1.0, "w": 1.0, "fut_traj": [[40.0, 40.0]] * 4 + [[8.0, 5.0], [40.0, 40.0]]}
    obs = obstacles_from_agents(agents_table([row]), ["s0"])
    assert collisions(turn, obs, CollisionConfig(rotate_footprint=False))[0].tolist() == [False] * 4 + [True, False]
    assert not collisions(turn, obs, CollisionConfig(rotate_footprint=True)).any()
    assert not collisions(turn, obs).any()  # the default rule turns the footprint


def test_footprint_heading_is_the_tangent_of_a_circular_arc():
    """A rear axle on a circle of radius 12 m at 0.3 rad per step (left): the tangent at step k is
    0.3 * (k + 1), exactly, where a chord's heading lags it by half a step (0.15 rad)."""
    from vlp.eval.metrics import footprint_headings

    r, w = 12.0, 0.3
    th = w * np.arange(1, 7)
    arc = np.stack([r * np.sin(th), r * (1 - np.cos(th))], -1)[None]  # (1, 6, 2), starts at the origin heading +x
    assert footprint_headings(arc)[0] == pytest.approx(th, abs=1e-9)
    assert trajectory_headings(arc)[0] == pytest.approx(th - w / 2, abs=1e-9)
    # a future that ends after 4 steps: the masked points (zeros here) do not turn the last valid one
    cut = arc.copy()
    cut[0, 4:] = 0.0
    mask = np.array([[True] * 4 + [False] * 2])
    h = footprint_headings(cut, mask=mask)[0]
    assert h[:3] == pytest.approx(th[:3], abs=1e-9) and h[3] == pytest.approx(th[3] - w / 2, abs=1e-9)


def test_a_footprint_turned_with_the_tangent_sits_on_a_turning_body():
    """A body 4.084 x 1.85 m whose rear axle drives a 10 m circle: obstacles 0.3 m beside its sides at every
    step never touch the turned footprint; the axis-aligned one (heading ignored) hits them once it turns."""
    from vlp.eval.metrics import Obstacles

    r, w = 10.0, 0.25
    th = w * np.arange(1, 7)
    arc = np.stack([r * np.sin(th), r * (1 - np.cos(th))], -1)[None]
    c = arc[0] + 1.44 * np.stack([np.cos(th), np.sin(th)], -1)  # the body centre at each step
    side = 1.85 / 2 + 0.3 + 0.25  # 0.3 m gap to a 0.5 m wide obstacle centred beyond it
    normal = np.stack([-np.sin(th), np.cos(th)], -1)
    xy = np.concatenate([c + side * normal, c - side * normal])
    obs = Obstacles(sample=np.zeros(12, int), step=np.tile(np.arange(6), 2), xy=xy, yaw=np.tile(th, 2),
                    lw=np.tile([[4.0, 0.5]], (12, 1)))
    assert not collisions(arc, obs).any()
    assert collisions(arc, obs, CollisionConfig(rotate_footprint=False))[0, 3:].all()


def test_stopped_car_keeps_its_heading():
    traj = np.array([[[0, 1], [0, 2], [0, 2.02], [0, 2.02], [1, 2.02], [1, 2.02]]], dtype=float)
    assert trajectory_headings(traj)[0] == pytest.approx([np.pi / 2] * 4 + [0, 0])


@pytest.mark.parametrize("rotate", [False, True])
def test_fast_collision_equals_the_rasterised_occupancy_grid(rotate):
    rng = np.random.default_rng(0)
    N, A = 6, 12
    rows = []
    for s in range(N):
        for _ in range(A):
            start = rng.uniform([-8, -8], [25, 8])
            vel = rng.uniform(-3, 3, size=2)
            rows.append({
                "sample_token": f"s{s}", "category": rng.choice(["vehicle.car", "human.pedestrian.adult"]),
                "l": rng.uniform(0.2, 5), "w": rng.uniform(0.2, 2.5),
                "fut_traj": [start + vel * 0.5 * (t + 1) for t in range(6)],
                "fut_yaw": rng.uniform(-np.pi, np.pi, size=6), "fut_mask": rng.random(6) > 0.2,
            })
    tokens = [f"s{s}" for s in range(N)]
    obs = obstacles_from_agents(agents_table(rows), tokens)
    cum = np.cumsum(rng.uniform([0, -1.5], [4, 1.5], size=(N, 6, 2)), axis=1)
    cfg = CollisionConfig(rotate_footprint=rotate)
    fast = collisions(cum, obs, cfg)
    slow = (occupancy_grid(obs, N, 6, cfg) & footprint_grid(cum, cfg)).any(axis=(-1, -2))
    assert fast.any() and not fast.all()  # the case exercises both outcomes
    np.testing.assert_array_equal(fast, slow)


def test_obstacles_from_a_pyarrow_table_with_fixed_size_lists():
    pa = pytest.importorskip("pyarrow")
    t = agents_table([parked(12.0, 0.0), parked(30.0, 0.0, token="s1")])
    table = pa.table({
        "sample_token": pa.array(list(t["sample_token"])),
        "category": pa.array(list(t["category"])),
        "l": pa.array(t["l"]), "w": pa.array(t["w"]),
        "fut_traj": pa.array(t["fut_traj"].tolist(), type=pa.list_(pa.list_(pa.float32(), 2), 6)),
        "fut_yaw": pa.array(t["fut_yaw"].tolist(), type=pa.list_(pa.float32(), 6)),
        "fut_mask": pa.array(t["fut_mask"].tolist(), type=pa.list_(pa.bool_(), 6)),
    })
    obs = obstacles_from_agents(table, ["s0"])
    assert len(obs) == 6 and np.allclose(obs.xy, [[12.0, 0.0]] * 6)
    assert collisions(STRAIGHT_5MS, obs).sum() == 3


def test_bev_iou_per_class_on_hand_masks():
    pred = np.zeros((2, 5, 4, 4), dtype=bool)
    gt = np.zeros_like(pred)
    pred[0, 0, :2, :2] = True  # 4 cells
    gt[0, 0, :2, :1] = True  # 2 cells, inside pred
    pred[1, 1, 0, 0] = True
    gt[1, 1, 3, 3] = True  # disjoint
    gt[0, 2] = pred[0, 2] = True  # identical
    iou = bev_iou(pred, gt)
    assert iou["vehicle"] == pytest.approx(2 / 4)
    assert iou["pedestrian"] == 0.0
    assert iou["divider"] == 1.0
    assert np.isnan(iou["ped_crossing"]) and np.isnan(iou["boundary"])  # empty union: undefined
    assert iou["mean"] == pytest.approx(0.5)

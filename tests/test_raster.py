"""Spec of `vlp/core/raster.py`: GT footprints -> BEV cell masks (cell in <=> its centre is inside)."""
import numpy as np
import pytest

from vlp.core.grid import BEVGrid
from vlp.core.raster import box_masks, ego_box, polygon_masks, polyline_masks

VAD = BEVGrid()  # x [-30, 30] x 100 rows, y [-15, 15] x 50 cols: 0.6 m cells
UNIT = BEVGrid(x_range=(-5.0, 5.0), y_range=(-5.0, 5.0), bev_h=10, bev_w=10)  # 1 m cells, centres at k + 0.5


def cells(mask):
    return set(zip(*map(list, np.nonzero(mask))))


def test_axis_aligned_box_covers_exactly_the_cells_whose_centres_it_contains():
    # 4 m long (x) by 2 m wide (y) at (10, 0): x in [8, 12], y in [-1, 1].
    # Row centres -29.7 + 0.6 i: 8.1 (i=63) ... 11.7 (i=69); column centres -14.7 + 0.6 j: -0.9 (j=23) ... 0.9 (j=26).
    m = box_masks([[10.0, 0.0, 4.0, 2.0, 0.0]], VAD)
    assert m.shape == (1, 100, 50) and m.dtype == bool
    assert cells(m[0]) == {(i, j) for i in range(63, 70) for j in range(23, 27)}


def test_a_quarter_turn_swaps_the_extents():
    # yaw = 90 deg: the 4 m length now runs along y: x in [9, 11] (rows 65..67), y in [-2, 2] (cols 22..27)
    m = box_masks([[10.0, 0.0, 4.0, 2.0, np.pi / 2]], VAD)
    assert cells(m[0]) == {(i, j) for i in range(65, 68) for j in range(22, 28)}
    # and the turn the other way gives the same footprint
    assert (box_masks([[10.0, 0.0, 4.0, 2.0, -np.pi / 2]], VAD) == m).all()


def test_rotated_box_matches_a_brute_force_point_test():
    rng = np.random.default_rng(0)
    n = 40
    boxes = np.c_[rng.uniform(-35, 35, n), rng.uniform(-18, 18, n), rng.uniform(0.5, 10, n), rng.uniform(0.5, 4, n), rng.uniform(-4, 4, n)]
    xs, ys = VAD.cell_centres()
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    for box, mask in zip(boxes, box_masks(boxes, VAD, min_one=False)):
        x, y, length, width, yaw = box
        u = np.cos(yaw) * (X - x) + np.sin(yaw) * (Y - y)
        v = -np.sin(yaw) * (X - x) + np.cos(yaw) * (Y - y)
        assert (mask == ((np.abs(u) <= length / 2) & (np.abs(v) <= width / 2))).all()


def test_a_box_smaller_than_a_cell_still_gets_the_cell_of_its_centre():
    m = box_masks([[0.2, 0.3, 0.1, 0.1, 0.3], [40.0, 0.0, 0.1, 0.1, 0.0]], UNIT)
    assert cells(m[0]) == {(5, 5)}  # covers no centre -> the cell containing (0.2, 0.3)
    assert not m[1].any()  # outside the grid: stays empty
    assert not box_masks([[0.2, 0.3, 0.1, 0.1, 0.3]], UNIT, min_one=False).any()


def test_a_box_partly_outside_the_grid_keeps_its_inside_part():
    m = box_masks([[4.5, 0.3, 3.0, 0.8, 0.0]], UNIT)  # x in [3, 6]: rows 8, 9 (centres 3.5, 4.5); y in [-0.1, 0.7]: col 5
    assert cells(m[0]) == {(8, 5), (9, 5)}


def test_the_ego_box_sits_ahead_of_the_rear_axle():
    (x, y, length, width, yaw), = ego_box()
    assert (x, y, length, width, yaw) == (1.44, 0.0, 4.084, 1.85, 0.0)
    rows, cols = np.nonzero(box_masks(ego_box(), VAD)[0])
    xs, ys = VAD.cell_centres()
    assert xs[rows].min() > -0.6 and xs[rows].max() < 3.5 and np.abs(ys[cols]).max() < 0.93


def test_no_boxes_gives_an_empty_stack():
    assert box_masks(np.zeros((0, 5)), VAD).shape == (0, 100, 50)


def test_polyline_marks_cells_within_half_the_width():
    # a line at x = 0.2 from y = -3 to 3, 1 m wide: only the row with centre x = 0.5 is within 0.5 m;
    # its centres y = -2.5 ... 2.5 (cols 2..7) are within reach, y = -3.5 is sqrt(0.3^2 + 0.5^2) > 0.5 away
    m = polyline_masks([np.array([[0.2, -3.0], [0.2, 3.0]])], UNIT, width_m=1.0)
    assert cells(m[0]) == {(5, j) for j in range(2, 8)}
    # the same line along x (a row-crossing line): one column, rows 2..7
    m = polyline_masks([np.array([[-3.0, 0.2], [3.0, 0.2]])], UNIT, width_m=1.0)
    assert cells(m[0]) == {(i, 5) for i in range(2, 8)}


def test_polyline_with_bends_and_a_single_point_match_the_distance_definition():
    rng = np.random.default_rng(1)
    lines = [rng.uniform([-35, -18], [35, 18], (k, 2)) for k in (1, 2, 3, 7, 12)]
    xs, ys = VAD.cell_centres()
    P = np.stack(np.meshgrid(xs, ys, indexing="ij"), -1)  # (H, W, 2)

    def dist(p, a, b):
        d = b - a
        t = np.clip(((p - a) @ d) / max(d @ d, 1e-12), 0, 1)
        return np.linalg.norm(p - (a + t[..., None] * d), axis=-1)

    for line, mask in zip(lines, polyline_masks(lines, VAD, width_m=1.5, min_one=False)):
        segs = list(zip(line[:-1], line[1:])) or [(line[0], line[0])]
        assert (mask == (np.min([dist(P, a, b) for a, b in segs], axis=0) <= 0.75)).all()


def test_a_polyline_thinner_than_the_cells_is_never_empty_in_range():
    # 0.1 m wide, between row centres: no centre within 0.05 m, so its vertices' cells are marked
    m = polyline_masks([np.array([[0.0, -2.2], [0.0, 2.2]]), np.zeros((0, 2))], UNIT, width_m=0.1)
    assert cells(m[0]) == {(5, 2), (5, 7)}
    assert not m[1].any()


def test_triangle_by_the_even_odd_rule():
    # x > 0, y > 0, x + y < 4.2 over centres k + 0.5: the 10 cells with cx + cy <= 4
    m = polygon_masks([np.array([[0.0, 0.0], [4.2, 0.0], [0.0, 4.2]])], UNIT)
    expected = {(i, j) for i in range(5, 10) for j in range(5, 10) if (i - 4.5) + (j - 4.5) <= 4.0}
    assert len(expected) == 10
    assert cells(m[0]) == expected


def test_polygon_vertex_order_and_closing_vertex_do_not_matter_and_self_overlap_is_even_odd():
    tri = np.array([[0.0, 0.0], [4.2, 0.0], [0.0, 4.2]])
    a = polygon_masks([tri, tri[::-1], np.vstack([tri, tri[:1]])], UNIT)
    assert (a[0] == a[1]).all() and (a[0] == a[2]).all()
    # a square traced twice: every inside centre is crossed an even number of times -> empty inside
    sq = np.array([[-2.0, -2.0], [2.0, -2.0], [2.0, 2.0], [-2.0, 2.0]])
    twice = polygon_masks([np.vstack([sq, sq])], UNIT, min_one=False)
    assert not twice.any()


@pytest.mark.parametrize("fn", [lambda s, g: polyline_masks(s, g, 1.0), polygon_masks])
def test_empty_lists_give_empty_stacks(fn):
    assert fn([], VAD).shape == (0, 100, 50)

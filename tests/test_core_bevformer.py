"""Spec of `vlp/core/bevformer.py`: a BEVFormer BEV (VAD / UniAD) in our (B, C, H, W) convention, and
GT boxes from our ego frame, the host's lidar frame and mmdet3d's box tensor into its cells.

The synthetic BEV encodes, in every query, the metric lidar position BEVFormer gives that query
(built as `get_reference_points` + `point_sampling` do), so a flipped or transposed axis fails.
"""
import math

import numpy as np
import pytest
import torch

from vlp.core.bevformer import BEVFormerLayout, lidar2ego_matrix
from vlp.core.raster import box_masks

# deliberately asymmetric and non-square, so a transpose or a wrong mirror cannot pass
LAYOUT = BEVFormerLayout(pc_range=(-12.0, -30.0, -2.0, 18.0, 36.0, 2.0), bev_h=66, bev_w=20)
NUSCENES_LIDAR2EGO = lidar2ego_matrix([0.943713, 0.0, 1.84023], [0.7071068, 0.0, 0.0, -0.7071068])


def bevformer_query_positions(layout, bs=2):
    """(bs, H*W, 2) lidar (x, y) of each BEV query, as BEVFormer computes them."""
    H, W, pc = layout.bev_h, layout.bev_w, layout.pc_range
    xs = torch.linspace(0.5, W - 0.5, W, dtype=torch.float64).view(1, 1, W).expand(1, H, W) / W
    ys = torch.linspace(0.5, H - 0.5, H, dtype=torch.float64).view(1, H, 1).expand(1, H, W) / H
    ref = torch.stack((xs, ys), -1).permute(0, 3, 1, 2).flatten(2).permute(0, 2, 1)[0]  # (H*W, 2), as ref_3d
    x = ref[:, 0] * (pc[3] - pc[0]) + pc[0]
    y = ref[:, 1] * (pc[4] - pc[1]) + pc[1]
    return torch.stack([x, y], -1)[None].repeat(bs, 1, 1)


def test_vad_and_uniad_bev_embed_become_our_grid_cell_for_cell():
    pos = bevformer_query_positions(LAYOUT)  # (B, H*W, 2): channel 0 lidar x, 1 lidar y
    xs, ys = LAYOUT.grid.cell_centres()  # ours: forward, left
    for layout, embed in (("bnc", pos), ("nbc", pos.permute(1, 0, 2))):
        bev = LAYOUT.to_bchw(embed, layout)  # (B, 2, H, W)
        assert bev.shape == (2, 2, LAYOUT.bev_h, LAYOUT.bev_w)
        # row i is x forward = lidar y; column j is y left = -lidar x
        np.testing.assert_allclose(bev[0, 1].numpy(), np.broadcast_to(xs[:, None], bev.shape[2:]), atol=1e-9)
        np.testing.assert_allclose(-bev[0, 0].numpy(), np.broadcast_to(ys[None, :], bev.shape[2:]), atol=1e-9)
        assert bev[0, 1, 0, 0] < bev[0, 1, -1, 0]  # row 0 rearmost
        assert -bev[0, 0, 0, 0] < -bev[0, 0, 0, -1]  # column 0 rightmost
        torch.testing.assert_close(LAYOUT.from_bchw(bev, layout), embed)


def test_the_layout_keeps_gradients_and_refuses_a_wrong_size():
    embed = torch.randn(1, LAYOUT.bev_h * LAYOUT.bev_w, 3, requires_grad=True)
    LAYOUT.to_bchw(embed)[0, 1, 2, 3].backward()
    n = 2 * LAYOUT.bev_w + (LAYOUT.bev_w - 1 - 3)  # row 2, mirrored column
    assert embed.grad[0, n, 1] == 1 and embed.grad.abs().sum() == 1
    with pytest.raises(ValueError, match="bev_h \\* bev_w = 66 \\* 20 = 1320"):
        LAYOUT.to_bchw(torch.zeros(1, 200, 3))
    with pytest.raises(ValueError, match="pc_range"):
        BEVFormerLayout((0, 0, 0, 0, 0, 0), 2, 2)


def pooled_lidar_position(boxes_fl):
    """Mean lidar (x, y) of the cells a box covers, read from the synthetic BEV."""
    bev = LAYOUT.to_bchw(bevformer_query_positions(LAYOUT, bs=1))[0].numpy()  # (2, H, W)
    m = box_masks(boxes_fl, LAYOUT.grid, frame="fl")[0]
    assert m.sum() >= 4
    return bev[0][m].mean(), bev[1][m].mean(), m


def test_a_box_in_the_host_lidar_frame_lands_on_its_cells():
    # 3 m x 3 m box 5 m right of and 10 m ahead of the lidar
    x, y, _ = pooled_lidar_position(LAYOUT.boxes_from_lidar([[5.0, 10.0, 4.0, 4.0, 0.0]]))
    assert (x, y) == pytest.approx((5.0, 10.0), abs=0.8)


def test_a_box_from_our_ego_frame_lands_where_the_lidar_sees_it():
    rot = lidar2ego_matrix([0.9, 0.1, 1.8], [math.cos(-0.8), 0.0, 0.0, math.sin(-0.8)])  # a lidar yawed -91.7 deg
    p_lidar = np.array([-4.0, 12.0, 0.0, 1.0])
    p_ego = rot @ p_lidar  # ahead and to the left of the car
    assert p_ego[0] > 10 and p_ego[1] > 3
    x, y, _ = pooled_lidar_position(LAYOUT.boxes_from_ego([[p_ego[0], p_ego[1], 4.0, 4.0, 0.0]], rot))
    assert (x, y) == pytest.approx((-4.0, 12.0), abs=0.8)
    # nuScenes' own extrinsic: an ego point 10.94 m ahead, 5 m right is lidar (5, 10)
    x, y, _ = pooled_lidar_position(LAYOUT.boxes_from_ego([[10.943713, -5.0, 4.0, 4.0, 0.0]], NUSCENES_LIDAR2EGO))
    assert (x, y) == pytest.approx((5.0, 10.0), abs=0.8)


@pytest.mark.parametrize("legacy", [True, False])
def test_mmdet3d_boxes_keep_their_length_along_their_heading(legacy):
    # a 12 m long, 2 m wide bus heading forward (lidar +y: devkit yaw pi/2 in the lidar frame)
    yaw = math.pi / 2
    row = [2.0, 0.0, 0.0, 2.0, 12.0, 3.0, -yaw - math.pi / 2] if legacy else [2.0, 0.0, 0.0, 12.0, 2.0, 3.0, yaw]
    x, y, m = pooled_lidar_position(LAYOUT.boxes_from_mmdet3d(torch.tensor([row + [0.0, 0.0]]), legacy=legacy))
    rows, cols = np.nonzero(m)
    extent_fwd = (rows.max() - rows.min() + 1) * LAYOUT.grid.dx
    extent_lat = (cols.max() - cols.min() + 1) * LAYOUT.grid.dy
    assert extent_fwd == pytest.approx(12.0, abs=2 * LAYOUT.grid.dx) and extent_lat == pytest.approx(2.0, abs=2 * LAYOUT.grid.dy)
    assert (x, y) == pytest.approx((2.0, 0.0), abs=0.8)

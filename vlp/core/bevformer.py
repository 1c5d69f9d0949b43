"""BEVFormer's BEV layout (VAD, UniAD) <-> our `(B, C, H, W)` grid, and GT boxes into its cells.

What this relies on (docs/integration.md "Frames and the BEV layout" says the same in words):

- **BEVFormer's queries** (`BEVFormerEncoder.get_reference_points` + `point_sampling`): query
  `n = h * bev_w + w` sits at lidar `x = pc_range[0] + (w + 0.5) / bev_w * (pc_range[3] - pc_range[0])`,
  `y = pc_range[1] + (h + 0.5) / bev_h * (pc_range[4] - pc_range[1])`: rows run along lidar y,
  columns along lidar x. VAD's `bev_embed` is `(B, bev_h * bev_w, C)` ("bnc"), UniAD's
  `(bev_h * bev_w, B, C)` ("nbc").
- **The host's frame** is nuScenes' LIDAR_TOP: x right, y forward, z up, origin at the sensor
  (about 0.94 m ahead of the ego pose, rotated about -90 deg about z: calibrated_sensor
  `rotation ~ [0.7071, 0, 0, -0.7071]`), so lidar y = ego forward, lidar x = ego right.
- **Our grid** (`vlp/core/grid.py`): rows along x forward (row 0 rearmost), columns along y left
  (column 0 rightmost). So BEVFormer's rows are ours, and its columns are ours mirrored (its
  column 0 is the leftmost, lidar `x = pc_range[0]`). The grid of a BEVFormer BEV in our
  convention is the **FL frame**: forward = lidar y, left = -lidar x, origin at the lidar:
  `BEVGrid(x_range=(pc_range[1], pc_range[4]), y_range=(-pc_range[3], -pc_range[0]))`.
- **Boxes**: our tables hold devkit boxes in the ego frame (`x y l w yaw`, yaw counter-clockwise
  from x forward); `boxes_from_ego` moves them into FL with the LIDAR_TOP extrinsic (lidar2ego).
  A devkit box in the lidar frame (yaw from lidar x) is `(f, l) = (y, -x)`, heading `yaw - pi/2`
  (`boxes_from_lidar`). mmdet3d < 1.0 (VAD and UniAD pin 0.17) stores `gt_bboxes_3d.tensor` as
  `(x, y, z, w, l, h, rot, ...)` with `rot = -yaw - pi/2` (the nuScenes converter's
  `np.concatenate([locs, dims(wlh), -rots - np.pi / 2])`); mmdet3d >= 1.0 as `(x, y, z, l, w, h,
  yaw)` (`boxes_from_mmdet3d(..., legacy=...)`).

numpy and torch only.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from vlp.core.grid import BEVGrid

LAYOUTS = ("bnc", "nbc")  # VAD: (B, H*W, C); UniAD: (H*W, B, C)


def _lidar2ego_2d(lidar2ego) -> tuple[np.ndarray, float]:
    """A (4, 4) lidar -> ego transform -> (translation xy (2,), yaw about z)."""
    T = np.asarray(lidar2ego, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"lidar2ego must be a (4, 4) transform (LIDAR_TOP -> ego), got {T.shape}")
    return T[:2, 3].copy(), math.atan2(T[1, 0], T[0, 0])


def lidar2ego_matrix(translation, rotation_wxyz) -> np.ndarray:
    """nuScenes calibrated_sensor (mmdet3d info `lidar2ego_translation`, `lidar2ego_rotation` w x y z) -> (4, 4)."""
    w, x, y, z = (float(v) for v in rotation_wxyz)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    T = np.eye(4)
    T[:3, :3] = [[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                 [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                 [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]]
    T[:3, 3] = np.asarray(translation, dtype=np.float64)[:3]
    return T


@dataclass(frozen=True)
class BEVFormerLayout:
    """A BEVFormer BEV (VAD / UniAD): its range and size, as the host's config gives them."""

    pc_range: tuple  # (x_min, y_min, z_min, x_max, y_max, z_max), host LIDAR_TOP frame (x right, y forward), m
    bev_h: int  # BEVFormer's bev_h: rows, along lidar y (VAD-base 200, VAD-tiny 100)
    bev_w: int  # BEVFormer's bev_w: columns, along lidar x

    def __post_init__(self):
        pc = tuple(float(v) for v in self.pc_range)
        if len(pc) != 6 or not (pc[0] < pc[3] and pc[1] < pc[4]):
            raise ValueError(f"pc_range must be (x_min, y_min, z_min, x_max, y_max, z_max) with min < max, got {self.pc_range}")
        object.__setattr__(self, "pc_range", pc)

    @property
    def grid(self) -> BEVGrid:
        """The cells of `to_bchw`'s map in our convention, in the FL frame (forward = lidar y,
        left = -lidar x, origin at the lidar): rasterise FL-frame footprints into this grid."""
        pc = self.pc_range
        return BEVGrid(x_range=(pc[1], pc[4]), y_range=(-pc[3], -pc[0]), bev_h=self.bev_h, bev_w=self.bev_w, frame="fl")

    # ------------------------------------------------------------------ feature maps
    def to_bchw(self, bev_embed, layout: str = "bnc"):
        """The host's `bev_embed` -> our `(B, C, H, W)` (a copy: the columns are mirrored).

        layout: "bnc" for VAD's `(B, bev_h * bev_w, C)`, "nbc" for UniAD's `(bev_h * bev_w, B, C)`.
        Differentiable: gradients of the VLP losses flow back into `bev_embed`.
        """
        H, W = self.bev_h, self.bev_w
        if layout not in LAYOUTS:
            raise ValueError(f"layout must be one of {LAYOUTS}, got {layout!r}")
        if bev_embed.dim() != 3:
            raise ValueError(f"bev_embed must be 3-d ({layout}), got shape {tuple(bev_embed.shape)}")
        n_axis = 1 if layout == "bnc" else 0
        if bev_embed.shape[n_axis] != H * W:
            raise ValueError(f"bev_embed {tuple(bev_embed.shape)} ({layout}) has {bev_embed.shape[n_axis]} queries, "
                             f"bev_h * bev_w = {H} * {W} = {H * W}")
        x = bev_embed if layout == "bnc" else bev_embed.permute(1, 0, 2)  # (B, H*W, C)
        x = x.reshape(x.shape[0], H, W, x.shape[2]).permute(0, 3, 1, 2)  # (B, C, H, W), BEVFormer's columns
        return x.flip(-1)  # (B, C, H, W): column 0 = rightmost (lidar x = x_max), as ours

    def from_bchw(self, bev, layout: str = "bnc"):
        """`to_bchw`'s inverse: our `(B, C, H, W)` -> the host's layout."""
        if layout not in LAYOUTS:
            raise ValueError(f"layout must be one of {LAYOUTS}, got {layout!r}")
        x = bev.flip(-1).permute(0, 2, 3, 1).reshape(bev.shape[0], self.bev_h * self.bev_w, bev.shape[1])  # (B, H*W, C)
        return x if layout == "bnc" else x.permute(1, 0, 2)

    # ------------------------------------------------------------------ geometry into the FL frame
    @staticmethod
    def points_from_lidar(xy) -> np.ndarray:
        """Host lidar-frame points `(K, 2)` (x right, y forward) -> FL `(K, 2)` (forward, left)."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        return np.stack([xy[:, 1], -xy[:, 0]], 1)

    @staticmethod
    def points_from_ego(xy, lidar2ego) -> np.ndarray:
        """Our ego-frame points `(K, 2)` -> FL `(K, 2)` with the sample's LIDAR_TOP -> ego transform (4, 4)."""
        t, yaw = _lidar2ego_2d(lidar2ego)
        d = np.asarray(xy, dtype=np.float64).reshape(-1, 2) - t  # (K, 2) relative to the lidar, ego axes
        c, s = math.cos(yaw), math.sin(yaw)
        lidar = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], 1)  # R^T d: lidar frame
        return BEVFormerLayout.points_from_lidar(lidar)

    @staticmethod
    def boxes_from_ego(boxes, lidar2ego) -> np.ndarray:
        """Our tables' boxes `(N, 5)` `(x, y, l, w, yaw)` in the ego frame -> `(N, 5)` in FL (for `box_masks(.., grid)`)."""
        boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 5)
        _, yaw = _lidar2ego_2d(lidar2ego)
        xy = BEVFormerLayout.points_from_ego(boxes[:, :2], lidar2ego)
        return np.c_[xy, boxes[:, 2:4], boxes[:, 4] - (yaw + math.pi / 2)]  # FL's forward axis is at yaw + pi/2 in ego

    @staticmethod
    def boxes_from_lidar(boxes) -> np.ndarray:
        """Devkit boxes in the host lidar frame `(N, 5)` `(x, y, l, w, yaw)`, yaw from lidar x -> `(N, 5)` in FL."""
        boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 5)
        return np.c_[BEVFormerLayout.points_from_lidar(boxes[:, :2]), boxes[:, 2:4], boxes[:, 4] - math.pi / 2]

    @staticmethod
    def boxes_from_mmdet3d(tensor, legacy: bool = True) -> np.ndarray:
        """`LiDARInstance3DBoxes.tensor` `(N, >= 7)` -> `(N, 5)` in FL.

        legacy (mmdet3d < 1.0, VAD / UniAD): `(x, y, z, w, l, h, rot)`, `rot = -yaw - pi/2`;
        else (mmdet3d >= 1.0): `(x, y, z, l, w, h, yaw)`.
        """
        t = tensor.detach().cpu().numpy() if hasattr(tensor, "detach") else np.asarray(tensor)
        t = np.asarray(t, dtype=np.float64)
        if t.ndim != 2 or t.shape[1] < 7:
            raise ValueError(f"expected an (N, >= 7) box tensor, got {t.shape}")
        if legacy:
            length, width, yaw = t[:, 4], t[:, 3], -t[:, 6] - math.pi / 2
        else:
            length, width, yaw = t[:, 3], t[:, 4], t[:, 6]
        return BEVFormerLayout.boxes_from_lidar(np.c_[t[:, 0], t[:, 1], length, width, yaw])

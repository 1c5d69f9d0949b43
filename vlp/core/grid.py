"""The BEV grid convention shared by the model, the VLP losses, rasterisation and plots.

BEV maps are `(B, C, H, W)` in the current ego frame (x forward, y left, metres):
row `i` (H axis) covers x in `[x_min + i*dx, x_min + (i+1)*dx)` (row 0 is the rearmost),
column `j` (W axis) covers y in `[y_min + j*dy, y_min + (j+1)*dy)` (column 0 is the rightmost).
Cell centres: `x_min + (i + 0.5) * dx`, `y_min + (j + 0.5) * dy`.
`frame` names the frame the ranges are in: "ego" (ours), or "fl" for a BEVFormer BEV's cells
(`vlp.core.bevformer.BEVFormerLayout.grid`: forward = lidar y, left = -lidar x, origin at the
lidar); the rasterisers refuse footprints given in another frame than the grid's.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class BEVGrid:
    x_range: tuple = (-30.0, 30.0)  # metres, ego frame, forward (VAD's perception range)
    y_range: tuple = (-15.0, 15.0)  # metres, ego frame, left
    bev_h: int = 100  # cells along x (rows)
    bev_w: int = 50  # cells along y (columns)
    frame: str = "ego"  # the frame of x_range / y_range: "ego" (ours) or "fl" (a BEVFormer BEV: BEVFormerLayout.grid)

    @property
    def dx(self) -> float:
        return (self.x_range[1] - self.x_range[0]) / self.bev_h

    @property
    def dy(self) -> float:
        return (self.y_range[1] - self.y_range[0]) / self.bev_w

    def cell_centres(self) -> tuple[np.ndarray, np.ndarray]:
        """Return `(xs (H,), ys (W,))` of the cell centres, in metres."""
        xs = self.x_range[0] + (np.arange(self.bev_h) + 0.5) * self.dx
        ys = self.y_range[0] + (np.arange(self.bev_w) + 0.5) * self.dy
        return xs, ys

    def to_cell(self, x, y):
        """Metric ego-frame coordinates -> fractional (row, col); floor gives the cell index."""
        return (np.asarray(x) - self.x_range[0]) / self.dx, (np.asarray(y) - self.y_range[0]) / self.dy

    def contains(self, x, y):
        x, y = np.asarray(x), np.asarray(y)
        return (x >= self.x_range[0]) & (x < self.x_range[1]) & (y >= self.y_range[0]) & (y < self.y_range[1])

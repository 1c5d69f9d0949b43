"""Depth supervision: lidar points -> per-feature-cell depth-bin labels, and training with the loss on."""
from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from vlp.model.depth import depth_loss, depth_targets, feature_hw

REPO = Path(__file__).resolve().parents[1]
FRONT = np.array([[0, 0, 1, 1.5], [-1, 0, 0, 0], [0, -1, 0, 1.5], [0, 0, 0, 1]], float)  # cam z -> ego x, 1.5 m up


pytestmark = pytest.mark.usefixtures("one_thread")


def test_feature_size_follows_the_strided_convolutions():
    assert feature_hw((96, 176), 3) == (12, 22) and feature_hw((90, 160), 3) == (12, 20)  # ceil at each stride-2 conv


def test_the_nearest_point_of_a_cell_gives_its_depth_bin():
    K = np.array([[80.0, 0, 80], [0, 80, 48], [0, 0, 1]])  # a 160x96 image, 8x8-pixel feature cells (20 x 12)
    # two points on the optical axis (pixel (80, 48) -> cell (6, 10)) at 10 m and 20 m: the nearer wins;
    # one point 1 m left of the axis at 5 m ahead: u = 80 - 80 * 1 / 5 = 64 -> column 8, row 6
    pts = np.array([[1.5 + 10, 0, 1.5], [1.5 + 20, 0, 1.5], [1.5 + 5, 1.0, 1.5]])
    t = depth_targets(pts, FRONT[None], K[None], (96, 160), (12, 20), depth_min=1.0, depth_max=45.0, bins=45)
    assert t.shape == (1, 12, 20) and t.dtype == np.int16
    assert t[0, 6, 10] == 9 and t[0, 6, 8] == 4  # bins are 1 m apart from 1 m: depth 10 -> bin 9, depth 5 -> bin 4
    assert (t >= 0).sum() == 2  # every other cell is unlabelled (-1)
    far = depth_targets(pts + [100, 0, 0], FRONT[None], K[None], (96, 160), (12, 20), 1.0, 45.0, 45)
    assert (far == -1).all()  # beyond the last bin: not a label


def test_depth_loss_ignores_unlabelled_cells_and_prefers_the_right_bin():
    t = torch.full((1, 1, 2, 2), -1, dtype=torch.int16)
    t[0, 0, 0, 0] = 3
    right = torch.zeros(1, 1, 8, 2, 2)
    right[0, 0, 3, 0, 0] = 5.0
    wrong = torch.zeros(1, 1, 8, 2, 2)
    wrong[0, 0, 6, 0, 0] = 5.0
    assert depth_loss(right, t) < depth_loss(wrong, t)
    none = torch.zeros(1, 1, 8, 2, 2, requires_grad=True)
    z = depth_loss(none, torch.full((1, 1, 2, 2), -1, dtype=torch.int16))
    z.backward()
    assert z.item() == 0.0 and none.grad is not None


def test_training_with_the_depth_loss_on_a_synthetic_world_with_lidar(tmp_path):
    """The real path: synth writes LIDAR_TOP files, the tables name them, the dataset labels the cells."""
    data, work = tmp_path / "data", tmp_path / "work"
    for argv in (["synth", "--out", str(data), "--scenes", "2", "--seed", "0", "--image-size", "320x180", "--quiet"],
                 ["build-tables", "--dataroot", str(data), "--work", str(work)]):
        subprocess.run([sys.executable, str(REPO / "cli.py"), *argv], check=True, cwd=REPO, capture_output=True)
    from vlp.model import config as C
    from vlp.model.data import DrivingDataset
    from vlp.train.train import train

    cfg = C.build("tiny", {"data": {"dataroot": str(data), "work": str(work), "train_split": "all"}, "vlp": {"mode": "none"},
                           "train": {"w_depth": 1.0, "max_steps": 3}})
    ds = DrivingDataset(cfg, "all", verbose=False)
    d = ds[len(ds) // 2]["depth"]  # (6, fH, fW)
    assert d.shape == (6, *feature_hw((72, 128), 3)) and 0.2 < (d >= 0).mean() < 1.0  # most ground cells get a label
    out = train(cfg, tmp_path / "run", progress=False)
    rows = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert out["step"] == 3 and all(np.isfinite(r["loss_depth"]) and r["loss_depth"] > 0 for r in rows)
    # a damaged point cloud (NaN points) or an empty one stops the depth-supervised dataset naming the file
    from data.lidar import pcd_bin_bytes, read_pcd_bin
    from vlp.core.errors import VLPError

    item = ds.items[len(ds) // 2]
    lidar = Path(item.lidar_file)
    pts = read_pcd_bin(lidar)
    pts[::7, 2] = np.nan
    lidar.write_bytes(pcd_bin_bytes(pts))
    with pytest.raises(VLPError, match=re.escape(str(lidar)) + rf": \d+ of {len(pts)} LIDAR_TOP points hold NaN or infinity"):
        DrivingDataset(cfg, "all", verbose=False)[len(ds) // 2]  # a new one: the first keeps its targets in memory
    lidar.write_bytes(b"")
    with pytest.raises(VLPError, match=rf"{re.escape(str(lidar))}: LIDAR_TOP point cloud is empty"):
        DrivingDataset(cfg, "all", verbose=False)[len(ds) // 2]

"""Depth supervision for the Lift-Splat depth bins from LIDAR_TOP points (BEVDepth's training-only loss).

Per sample and camera, the keyframe's lidar points (in the current ego frame, `lidar2ego` of the
samples table) are projected into the resized image (`data.lidar.project_to_cameras`); each
feature cell of the backbone's output grid (stride s: pixel (u, v) -> cell (v // s_h, u // s_w))
takes the *nearest* point's depth along the optical axis (BEVDepth keeps the minimum too: an
occluder in front wins), turned into the index of the nearest depth-bin centre. Cells without a
point, or whose depth lies outside [depth_min - step/2, depth_max + step/2], are -1 (ignored).
The loss is cross-entropy of the depth logits against these indices over the labelled cells.
On real nuScenes and on the synthetic world the same code runs: only the .pcd.bin files differ.
It adds nothing at inference (the depth logits exist anyway; only the loss is new).
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from data.lidar import project_to_cameras


def feature_hw(image_hw: tuple, n_strided: int) -> tuple[int, int]:
    """The backbone's output size: each stride-2 3x3 conv (padding 1) maps n -> ceil(n / 2)."""
    h, w = image_hw
    for _ in range(n_strided):
        h, w = (h + 1) // 2, (w + 1) // 2
    return h, w


def depth_targets(points_ego: np.ndarray, cam2ego: np.ndarray, intrinsics: np.ndarray, image_hw: tuple,
                  feat_hw: tuple, depth_min: float, depth_max: float, bins: int) -> np.ndarray:
    """(N, fH, fW) int16 depth-bin index per feature cell (-1: no label)."""
    H, W = image_hw
    fH, fW = feat_hw
    step = (depth_max - depth_min) / max(bins - 1, 1)
    out = np.full((len(cam2ego), fH, fW), -1, np.int16)
    for n, (u, v, d) in enumerate(project_to_cameras(points_ego, cam2ego, intrinsics, image_hw)):
        if len(d) == 0:
            continue
        r = np.clip((np.asarray(v) * fH / H).astype(np.int64), 0, fH - 1)
        c = np.clip((np.asarray(u) * fW / W).astype(np.int64), 0, fW - 1)
        near = np.full(fH * fW, np.inf)
        np.minimum.at(near, r * fW + c, np.asarray(d, dtype=np.float64))
        ok = np.isfinite(near) & (near >= depth_min - step / 2) & (near <= depth_max + step / 2)
        idx = np.clip(np.rint((near - depth_min) / step), 0, bins - 1)
        out[n].reshape(-1)[ok] = idx[ok].astype(np.int16)
    return out


def depth_loss(depth_logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Cross-entropy of `depth_logits (B, N, D, fH, fW)` against `target (B, N, fH, fW)` (-1 ignored);
    a 0 that keeps the graph when no cell is labelled."""
    D = depth_logits.shape[2]
    logits = depth_logits.float().permute(0, 1, 3, 4, 2).reshape(-1, D)  # (B*N*fH*fW, D)
    t = target.long().reshape(-1)
    if not (t >= 0).any():
        return logits.sum() * 0.0
    return F.cross_entropy(logits, t, ignore_index=-1)

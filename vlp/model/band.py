"""CAM_FRONT's horizon band at a higher resolution than the backbone's input (issue 19, `model.front_band`).

A red lamp is 0.5 x 0.42 m at the far side of a junction: 2-3 px at 25 m in the `small` preset's 176x96
input, 5-6 px in the synthetic world's 400x225 JPEG. `bench/bench_frontcrop.py` found that a small CNN on
the rows of CAM_FRONT where lamps appear, at the JPEG's resolution, told during training where the ego must
stop (`train.w_stop`), reads the stop flag on val (AUC 0.89 at 160 train scenes) and takes the planner to
0.79 - 0.84x `ego-mlp-full`. This module cuts that band out of a camera image; `vlp.model.model.FrontBand`
is the CNN.

The band: the image resized to `width` pixels (aspect kept; a no-op for the synthetic world's 400x225), then
the rows from where the highest lamp (LAMP_TOP_M above the road) appears at NEAREST_M ahead down to
BELOW_PX rows under the horizon. One geometry per dataset: the first sample's CAM_FRONT calibration (the
closed loop computes it from the world's rig, the same numbers).
"""
from __future__ import annotations

import math

import numpy as np

from vlp.core.errors import VLPError
from vlp.model.image_cache import decode_resized

LAMP_TOP_M = 3.85 + 0.3  # the synthetic world's red lamp centre (3.85 m above the road) plus a margin
NEAREST_M = 8.0  # the nearest distance at which a lamp must still be in the band
BELOW_PX = 4  # rows kept under the horizon (cy) at the band's scale
BAND_CHANNEL = "CAM_FRONT"


def band_geometry(intrinsic, width: float, height: float, cam_height_m: float, out_w: int) -> tuple[int, int, int]:
    """(H, r0, r1): the resized image's height and the band's rows [r0, r1) in it, for a camera of
    `intrinsic` (3, 3) at `width` x `height` px mounted `cam_height_m` above the road, resized to `out_w` wide."""
    K = np.asarray(intrinsic, np.float64)
    if width <= 0 or height <= 0 or K.shape != (3, 3) or K[1, 1] <= 0:
        raise VLPError(f"{BAND_CHANNEL}: cannot place the front band (intrinsic {K.tolist()}, size {width}x{height})")
    s = out_w / float(width)
    H = max(1, int(round(height * s)))
    cy, fy = K[1, 2] * s, K[1, 1] * s
    top = cy - fy * (LAMP_TOP_M - cam_height_m) / NEAREST_M
    r0, r1 = max(0, int(math.floor(top))), min(H, int(math.ceil(cy + BELOW_PX)))
    if r1 - r0 < 8:
        raise VLPError(f"{BAND_CHANNEL}: the front band has {max(0, r1 - r0)} rows of {H} (from row {r0} to {r1}); the "
                       f"camera's horizon (cy {cy:.1f} px) is not inside the image")
    return H, r0, r1


def decode_band(path, out_w: int, out_h: int, r0: int, r1: int) -> np.ndarray:
    """The band of one image file (a path or a file object) as uint8 (3, r1 - r0, out_w)."""
    return np.ascontiguousarray(decode_resized(path, out_h, out_w)[:, r0:r1])

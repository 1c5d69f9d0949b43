"""LIDAR_TOP point clouds in the nuScenes format, and their projection into the cameras.

The same code serves real nuScenes and the synthetic world (data/synth_lidar.py writes the
files), so depth targets (BEVDepth-style supervision of the depth bins) are built one way:

    pts = read_pcd_bin(dataroot / samples_row["lidar_filename"])            # (P, 5) lidar frame
    ego = points_to_ego(pts, np.reshape(samples_row["lidar2ego"], (4, 4)))   # (P, 3) current ego frame
    for u, v, depth in project_to_cameras(ego, cam2ego (N, 4, 4), intrinsics (N, 3, 3), (H, W)): ...

File format (`samples/LIDAR_TOP/*.pcd.bin`, as the devkit's `LidarPointCloud.from_file`):
little-endian float32, 5 values per point: x, y, z (metres, LIDAR_TOP sensor frame: on
nuScenes x right, y forward, z up), intensity, ring index (the laser, 0..31). No header.

`lidar2ego` (samples table) maps the lidar frame into the sample's current ego frame, which
is the ego pose at the LIDAR_TOP keyframe's own timestamp: it is the LIDAR_TOP calibration.
`cam2ego` (cameras table) maps each camera's frame (x right, y down, z forward) into the same
frame, ego motion between the camera and lidar timestamps included.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from vlp.core.errors import VLPError
from data.geometry import apply_transform

PCD_FIELDS = ("x", "y", "z", "intensity", "ring")  # per point, float32
NEAR_DEPTH = 0.1  # m: points closer to a camera's optical centre than this are not projected


def read_pcd_bin(path: str | os.PathLike) -> np.ndarray:
    """A nuScenes `.pcd.bin` -> `(P, 5)` float32 (x, y, z, intensity, ring) in the lidar frame.
    VLPError naming the file when it is missing, empty, its size is not a whole number of points,
    or a point holds NaN or infinity (real nuScenes sweeps hold neither; such a point would enter
    the depth targets, so the file is refused rather than the points dropped)."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except FileNotFoundError:
        raise VLPError(f"{p}: LIDAR_TOP point cloud missing") from None
    except OSError as e:
        raise VLPError(f"{p}: cannot read the LIDAR_TOP point cloud: {e.strerror}") from None
    width = 4 * len(PCD_FIELDS)
    if len(raw) % width:
        raise VLPError(f"{p}: {len(raw)} bytes is not a whole number of {len(PCD_FIELDS)}-float32 points "
                       f"({width} bytes each); expected a nuScenes .pcd.bin")
    if not raw:
        raise VLPError(f"{p}: LIDAR_TOP point cloud is empty (0 bytes); the depth loss needs its points "
                       "(restore the file, or train without the depth loss)")
    pts = np.frombuffer(raw, dtype="<f4").reshape(-1, len(PCD_FIELDS)).astype(np.float32)
    bad = ~np.isfinite(pts).all(axis=1)
    if bad.any():
        raise VLPError(f"{p}: {int(bad.sum())} of {len(pts)} LIDAR_TOP points hold NaN or infinity (first: point "
                       f"{int(np.flatnonzero(bad)[0])}); a damaged point cloud: restore the file")
    return pts


def pcd_bin_bytes(points: np.ndarray) -> bytes:
    """`(P, 5)` (x, y, z, intensity, ring) -> the bytes of a nuScenes `.pcd.bin`."""
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != len(PCD_FIELDS):
        raise ValueError(f"points must be (P, {len(PCD_FIELDS)}), got {points.shape}")
    return np.ascontiguousarray(points, dtype="<f4").tobytes()


def points_to_ego(points: np.ndarray, lidar2ego: np.ndarray) -> np.ndarray:
    """Lidar-frame points `(P, >=3)` -> `(P, 3)` in the ego frame of the row-major 4x4 `lidar2ego`."""
    return apply_transform(np.asarray(lidar2ego, dtype=np.float64).reshape(4, 4), np.asarray(points)[:, :3])


def project_to_cameras(points_ego: np.ndarray, cam2ego: np.ndarray, intrinsics: np.ndarray,
                       image_hw) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Ego-frame points `(P, 3)` into N cameras -> a list of N tuples `(u, v, depth)` of `(M_i,)`
    float32 arrays: column and row in the intrinsics' pixel coordinates (K @ p / z) and the
    depth along the camera's optical axis (its z), in metres.

    Only points in front of the camera (depth > NEAR_DEPTH) that land inside the image
    (0 <= u < W, 0 <= v < H, so `int(v), int(u)` index an H x W image or a depth map) are
    kept, in the input order. For a resized image, scale K's first two rows and image_hw alike. `cam2ego (N, 4, 4)` maps camera
    coordinates (x right, y down, z forward) into the ego frame; `intrinsics (N, 3, 3)`;
    `image_hw` is one (H, W) for every camera or `(N, 2)` per camera.
    """
    P = np.asarray(points_ego, dtype=np.float64).reshape(-1, 3)
    T = np.asarray(cam2ego, dtype=np.float64).reshape(-1, 4, 4)
    K = np.asarray(intrinsics, dtype=np.float64).reshape(-1, 3, 3)
    if len(T) != len(K):
        raise ValueError(f"{len(T)} cam2ego transforms but {len(K)} intrinsics")
    hw = np.broadcast_to(np.asarray(image_hw, dtype=np.float64).reshape(-1, 2), (len(T), 2))
    out = []
    for n in range(len(T)):
        R, t = T[n, :3, :3], T[n, :3, 3]
        cam = (P - t) @ R                                     # (P, 3) = R^T (p - t), camera frame
        z = cam[:, 2]
        front = z > NEAR_DEPTH
        uvw = cam[front] @ K[n].T
        u, v = uvw[:, 0] / uvw[:, 2], uvw[:, 1] / uvw[:, 2]
        H, W = hw[n]
        inside = (u >= 0) & (u < W) & (v >= 0) & (v < H)
        out.append((u[inside].astype(np.float32), v[inside].astype(np.float32), z[front][inside].astype(np.float32)))
    return out

"""Rigid-body geometry for nuScenes-format data: quaternions (w, x, y, z), yaw, 4x4 transforms.

All functions are vectorised over leading axes: a quaternion array is `(..., 4)`,
a rotation `(..., 3, 3)`, a transform `(..., 4, 4)`. nuScenes stores rotations as
unit quaternions in (w, x, y, z) order (pyquaternion's order); the yaw of a box or
pose is the heading of its rotated x axis in the xy plane (devkit `quaternion_yaw`).
"""
from __future__ import annotations

import math

import numpy as np


def quat_norm(q: np.ndarray) -> np.ndarray:
    """Euclidean norm of quaternions `(..., 4)` -> `(...)`."""
    return np.linalg.norm(np.asarray(q, dtype=np.float64), axis=-1)


def normalize_quat(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Unit quaternions (w, x, y, z) `(..., 4)` -> rotation matrices `(..., 3, 3)`.

    The quaternion is normalised first, so tiny rounding in stored values does not
    leak into the matrix (callers validate the norm beforehand).
    """
    q = normalize_quat(q)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    r = np.empty(q.shape[:-1] + (3, 3), dtype=np.float64)
    r[..., 0, 0] = 1 - 2 * (y * y + z * z)
    r[..., 0, 1] = 2 * (x * y - w * z)
    r[..., 0, 2] = 2 * (x * z + w * y)
    r[..., 1, 0] = 2 * (x * y + w * z)
    r[..., 1, 1] = 1 - 2 * (x * x + z * z)
    r[..., 1, 2] = 2 * (y * z - w * x)
    r[..., 2, 0] = 2 * (x * z - w * y)
    r[..., 2, 1] = 2 * (y * z + w * x)
    r[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return r


def quat_x_axis(q: np.ndarray) -> np.ndarray:
    """First column of the rotation matrix (the rotated x axis) of quaternions `(..., 4)` -> `(..., 3)`;
    all a yaw needs, at a third of `quat_to_matrix`'s cost."""
    q = normalize_quat(q)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack([1 - 2 * (y * y + z * z), 2 * (x * y + w * z), 2 * (x * z - w * y)], axis=-1)


def yaw_to_quat(yaw: np.ndarray) -> np.ndarray:
    """Rotation by `yaw` rad about +z -> quaternion (w, x, y, z) `(..., 4)`."""
    yaw = np.asarray(yaw, dtype=np.float64)
    out = np.zeros(yaw.shape + (4,), dtype=np.float64)
    out[..., 0] = np.cos(yaw / 2)
    out[..., 3] = np.sin(yaw / 2)
    return out


def matrix_yaw(r: np.ndarray) -> np.ndarray:
    """Heading of the rotated x axis in the xy plane, `(..., 3, 3)` -> `(...)` rad in (-pi, pi]."""
    r = np.asarray(r)
    return np.arctan2(r[..., 1, 0], r[..., 0, 0])


def quat_yaw(q: np.ndarray) -> np.ndarray:
    """Yaw of quaternions (w, x, y, z) `(..., 4)` -> `(...)` rad (devkit `quaternion_yaw`)."""
    return matrix_yaw(quat_to_matrix(q))


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """Wrap angles to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def make_transform(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """Rotation `(..., 3, 3)` or quaternion `(..., 4)` and translation `(..., 3)` -> `(..., 4, 4)`.

    The transform maps points of the child frame into the parent frame:
    `p_parent = R @ p_child + t` (nuScenes' sensor->ego and ego->global convention).
    """
    rotation = np.asarray(rotation, dtype=np.float64)
    if rotation.shape[-1] == 4:
        rotation = quat_to_matrix(rotation)
    translation = np.asarray(translation, dtype=np.float64)
    shape = np.broadcast_shapes(rotation.shape[:-2], translation.shape[:-1])
    t = np.zeros(shape + (4, 4), dtype=np.float64)
    t[..., :3, :3] = rotation
    t[..., :3, 3] = translation
    t[..., 3, 3] = 1.0
    return t


def invert_transform(t: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms `(..., 4, 4)` (R^T, -R^T t)."""
    t = np.asarray(t, dtype=np.float64)
    r = t[..., :3, :3]
    rt = np.swapaxes(r, -1, -2)
    out = np.zeros_like(t)
    out[..., :3, :3] = rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", rt, t[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def apply_transform(t: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply transforms `(..., 4, 4)` to points `(..., 3)` (broadcasting) -> `(..., 3)`."""
    t = np.asarray(t, dtype=np.float64)
    points = np.asarray(points, dtype=np.float64)
    return np.einsum("...ij,...j->...i", t[..., :3, :3], points) + t[..., :3, 3]


def global_to_ego(points: np.ndarray, ego_rotation: np.ndarray, ego_translation: np.ndarray) -> np.ndarray:
    """Global points `(..., 3)` into the ego frame of a pose (R `(..., 3, 3)`, t `(..., 3)`):
    `R^T (p - t)` -> `(..., 3)`."""
    d = np.asarray(points, dtype=np.float64) - ego_translation
    return np.einsum("...ji,...j->...i", ego_rotation, d)


def global_to_ego_xy(points_xy: np.ndarray, ego_yaw_cos_sin: tuple[np.ndarray, np.ndarray],
                     ego_xy: np.ndarray) -> np.ndarray:
    """2-D version with a yaw-only ego rotation: points `(..., 2)` -> `(..., 2)` in the ego frame.

    `ego_yaw_cos_sin` = (cos yaw, sin yaw) broadcastable to points[..., 0].
    """
    c, s = ego_yaw_cos_sin
    dx = points_xy[..., 0] - ego_xy[..., 0]
    dy = points_xy[..., 1] - ego_xy[..., 1]
    return np.stack([c * dx + s * dy, -s * dx + c * dy], axis=-1)


def obb_overlap(c1, h1, yaw1, c2, h2, yaw2) -> np.ndarray:
    """Separating-axis test in the xy plane of one box (centre (2,), half sizes (2,) (l/2, w/2), yaw) against many
    (centres (n, 2), half sizes (n, 2), yaws (n,)) -> (n,) bool."""
    d = c2 - c1[None]
    u1 = np.array([[math.cos(yaw1), math.sin(yaw1)], [-math.sin(yaw1), math.cos(yaw1)]])  # (2 axes, 2)
    u2 = np.stack([np.stack([np.cos(yaw2), np.sin(yaw2)], -1), np.stack([-np.sin(yaw2), np.cos(yaw2)], -1)], 1)  # (n, 2, 2)
    sep = np.zeros(len(c2), bool)
    for a in range(2):  # box 1's axes
        ax = u1[a]
        r2 = np.abs(u2[:, 0] @ ax) * h2[:, 0] + np.abs(u2[:, 1] @ ax) * h2[:, 1]
        sep |= np.abs(d @ ax) > h1[a] + r2
    for a in range(2):  # the others' axes
        ax = u2[:, a]  # (n, 2)
        r1 = np.abs(ax @ u1[0]) * h1[0] + np.abs(ax @ u1[1]) * h1[1]
        sep |= np.abs((d * ax).sum(1)) > r1 + h2[:, a]
    return ~sep

"""Rotation matrices of URDF roll/pitch/yaw and of PyBullet quaternions (numpy, no torch:
the labeler's processes and the request specs use them without loading torch)."""

from __future__ import annotations

import math

import numpy as np

__all__ = ["rotation_from_quaternion", "rotation_from_rpy", "rotations_from_quaternions"]


def rotation_from_rpy(rpy: tuple[float, float, float]) -> np.ndarray:
    """URDF fixed-axis roll/pitch/yaw: R = Rz(yaw)·Ry(pitch)·Rx(roll)."""
    r, p, y = rpy
    rx = np.array([[1, 0, 0], [0, math.cos(r), -math.sin(r)], [0, math.sin(r), math.cos(r)]])
    ry = np.array([[math.cos(p), 0, math.sin(p)], [0, 1, 0], [-math.sin(p), 0, math.cos(p)]])
    rz = np.array([[math.cos(y), -math.sin(y), 0], [math.sin(y), math.cos(y), 0], [0, 0, 1]])
    return rz @ ry @ rx


def rotation_from_quaternion(q: tuple[float, float, float, float]) -> np.ndarray:
    """Rotation matrix of a quaternion [x, y, z, w] (normalised first)."""
    return rotations_from_quaternions(np.asarray(q, dtype=np.float64)[None])[0]


def rotations_from_quaternions(q: np.ndarray) -> np.ndarray:
    """Rotation matrices (m, 3, 3) of quaternions (m, 4) [x, y, z, w] (normalised first)."""
    x, y, z, w = (q / np.linalg.norm(q, axis=1, keepdims=True)).T
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], axis=1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], axis=1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], axis=1),
        ],
        axis=1,
    )

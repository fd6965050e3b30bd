"""Small rotation helpers (numpy, batched over leading dimensions). Quaternions are (w, x, y, z)."""

from __future__ import annotations

import numpy as np


def wrap_angle(angle: np.ndarray | float) -> np.ndarray:
    """Wraps angles to [-pi, pi)."""
    return (np.asarray(angle) + np.pi) % (2.0 * np.pi) - np.pi


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a * b."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    # One product (the resets' IK loops) runs on Python floats: the same float64 operations in the same
    # order, so the same bits, at a tenth of the cost of the array expressions.
    single = a.shape == b.shape == (4,)
    w1, x1, y1, z1 = a.tolist() if single else np.moveaxis(a, -1, 0)
    w2, x2, y2, z2 = b.tolist() if single else np.moveaxis(b, -1, 0)
    product = [
        w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
        w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
        w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
    ]
    return np.array(product) if single else np.stack(product, axis=-1)


def quat_conjugate(q: np.ndarray) -> np.ndarray:
    """Conjugate (inverse of a unit quaternion)."""
    q = np.asarray(q, dtype=np.float64)
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def quat_from_euler(roll: np.ndarray | float, pitch: np.ndarray | float, yaw: np.ndarray | float) -> np.ndarray:
    """Quaternion of intrinsic z-y'-x'' (yaw, pitch, roll) angles: q = qz(yaw) qy(pitch) qx(roll)."""
    roll, pitch, yaw = (np.asarray(v, dtype=np.float64) for v in (roll, pitch, yaw))
    cr, sr = np.cos(roll / 2), np.sin(roll / 2)
    cp, sp = np.cos(pitch / 2), np.sin(pitch / 2)
    cy, sy = np.cos(yaw / 2), np.sin(yaw / 2)
    return np.stack(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ],
        axis=-1,
    )


def yaw_from_quat(q: np.ndarray) -> np.ndarray:
    """Heading (rotation about world z) of a body quaternion."""
    w, x, y, z = np.moveaxis(np.asarray(q, dtype=np.float64), -1, 0)
    return np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def yaw_from_rotation(matrix: np.ndarray) -> np.ndarray:
    """Heading of a body rotation matrix (..., 3, 3)."""
    matrix = np.asarray(matrix)
    return np.arctan2(matrix[..., 1, 0], matrix[..., 0, 0])


def quat_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rotation angle between two orientations, in [0, pi] (sign of q ignored)."""
    dot = np.abs(np.sum(np.asarray(a) * np.asarray(b), axis=-1))
    return 2.0 * np.arccos(np.clip(dot, 0.0, 1.0))

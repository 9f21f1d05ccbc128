"""Rigid transforms: quaternions, 4x4 matrices, interpolation, applying poses to points."""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "interpolate_pose",
    "invert",
    "matrix_from_quat",
    "matrix_from_xyz_quat",
    "matrix_from_xyz_rpy",
    "quat_from_matrix",
    "rot_rpy",
    "rot_x",
    "rot_y",
    "rot_z",
    "rotation_angle_deg",
    "slerp",
    "transform_points",
]


def matrix_from_quat(q: np.ndarray) -> np.ndarray:
    """Rotation matrix from a quaternion (qx, qy, qz, qw); normalises the input."""
    x, y, z, w = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def quat_from_matrix(r: np.ndarray) -> np.ndarray:
    """Quaternion (qx, qy, qz, qw), qw >= 0, from a rotation matrix (Shepperd's method)."""
    m = np.asarray(r, dtype=np.float64)[:3, :3]
    tr = np.trace(m)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s, (m[1, 0] - m[0, 1]) / s]
    quat = np.asarray(q)
    quat /= np.linalg.norm(quat)
    return -quat if quat[3] < 0 else quat


def rot_x(angle: float) -> np.ndarray:
    """3x3 rotation about +x by ``angle`` radians."""
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(angle: float) -> np.ndarray:
    """3x3 rotation about +y by ``angle`` radians."""
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(angle: float) -> np.ndarray:
    """3x3 rotation about +z by ``angle`` radians (a yaw)."""
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_rpy(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """3x3 rotation ``Rz(yaw) @ Ry(pitch) @ Rx(roll)`` from the three matrices above.

    The same convention as :func:`matrix_from_xyz_rpy`, which writes the product out in closed
    form: the two can differ in the last bit, so code that must reproduce its output bit for bit
    keeps using the one it used.
    """
    return rot_z(yaw) @ rot_y(pitch) @ rot_x(roll)


def matrix_from_xyz_quat(xyz: np.ndarray, q: np.ndarray) -> np.ndarray:
    """4x4 transform from a translation and a quaternion (qx, qy, qz, qw)."""
    t = np.eye(4)
    t[:3, :3] = matrix_from_quat(q)
    t[:3, 3] = xyz
    return t


def matrix_from_xyz_rpy(x: float, y: float, z: float, roll: float, pitch: float, yaw: float) -> np.ndarray:
    """4x4 transform from a translation and roll/pitch/yaw in radians (R = Rz(yaw) Ry(pitch) Rx(roll))."""
    cr, sr, cp, sp, cy, sy = (
        np.cos(roll),
        np.sin(roll),
        np.cos(pitch),
        np.sin(pitch),
        np.cos(yaw),
        np.sin(yaw),
    )
    t = np.eye(4)
    t[:3, :3] = np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )
    t[:3, 3] = (x, y, z)
    return t


def invert(t: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 transform."""
    out = np.eye(4)
    r = t[:3, :3]
    out[:3, :3] = r.T
    out[:3, 3] = -r.T @ t[:3, 3]
    return out


def transform_points(t: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to (N, 3) points; float64 math, float64 result."""
    p = np.asarray(points, dtype=np.float64)
    # (R @ P^T)^T, not P @ R^T: numpy's (N,3) @ (3,3) path measured 6x slower here (78 vs 13 ms at 250k).
    return np.ascontiguousarray((t[:3, :3] @ p.T).T) + t[:3, 3]


def slerp(q0: np.ndarray, q1: np.ndarray, s: float) -> np.ndarray:
    """Spherical linear interpolation between unit quaternions (qx, qy, qz, qw), s in [0, 1]."""
    q0 = np.asarray(q0, dtype=np.float64)
    q1 = np.asarray(q1, dtype=np.float64)
    dot = float(np.dot(q0, q1))
    if dot < 0.0:  # take the short way round
        q1, dot = -q1, -dot
    if dot > 0.9995:  # nearly parallel: lerp is exact enough and avoids dividing by ~0
        q = q0 + s * (q1 - q0)
        return q / np.linalg.norm(q)
    theta = np.arccos(dot)
    return (np.sin((1 - s) * theta) * q0 + np.sin(s * theta) * q1) / np.sin(theta)


def interpolate_pose(t0: np.ndarray, t1: np.ndarray, s: float) -> np.ndarray:
    """Pose between two 4x4 poses: linear in translation, SLERP in rotation."""
    q = slerp(quat_from_matrix(t0), quat_from_matrix(t1), s)
    out = np.eye(4)
    out[:3, :3] = matrix_from_quat(q)
    out[:3, 3] = (1 - s) * t0[:3, 3] + s * t1[:3, 3]
    return out


def rotation_angle_deg(r: np.ndarray) -> float:
    """Angle of a rotation (3x3 or the rotation part of a 4x4) in degrees."""
    c = (np.trace(np.asarray(r)[:3, :3]) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))

"""Small vectorised SE(3) helpers shared by every stage (ENU world, x-forward vehicle)."""

from __future__ import annotations

import numpy as np


def euler_to_matrix(roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """R = Rz(yaw) Ry(pitch) Rx(roll) for arrays of angles (rad) -> (..., 3, 3)."""
    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    R = np.empty(np.shape(roll) + (3, 3))
    R[..., 0, 0] = cy * cp
    R[..., 0, 1] = cy * sp * sr - sy * cr
    R[..., 0, 2] = cy * sp * cr + sy * sr
    R[..., 1, 0] = sy * cp
    R[..., 1, 1] = sy * sp * sr + cy * cr
    R[..., 1, 2] = sy * sp * cr - cy * sr
    R[..., 2, 0] = -sp
    R[..., 2, 1] = cp * sr
    R[..., 2, 2] = cp * cr
    return R


def matrix_to_euler(R: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Inverse of `euler_to_matrix`: (roll, pitch, yaw) in rad, pitch in [-pi/2, pi/2]."""
    pitch = -np.arcsin(np.clip(R[..., 2, 0], -1.0, 1.0))
    roll = np.arctan2(R[..., 2, 1], R[..., 2, 2])
    yaw = np.arctan2(R[..., 1, 0], R[..., 0, 0])
    return roll, pitch, yaw


def make_poses(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Stack rotations (P, 3, 3) and translations (P, 3) into poses (P, 4, 4)."""
    T = np.zeros(R.shape[:-2] + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """Wrap angles to (-pi, pi]."""
    return np.pi - np.mod(np.pi - a, 2 * np.pi)


def track_length(positions: np.ndarray) -> float:
    """Length of a polyline (P, 3) in metres."""
    return float(np.linalg.norm(np.diff(positions, axis=0), axis=1).sum()) if len(positions) else 0.0


def world_to_vehicle_inplace(points: np.ndarray, poses: np.ndarray, offsets: np.ndarray,
                              chunk_pings: int = 1024) -> None:
    """p_vehicle = R^T (p_world - t), per ping, in blocks to bound temporary memory."""
    counts = np.diff(offsets)
    for s in range(0, len(poses), chunk_pings):
        e = min(s + chunk_pings, len(poses))
        a, b = offsets[s], offsets[e]
        idx = np.repeat(np.arange(e - s), counts[s:e])
        local = points[a:b] - poses[s:e, :3, 3][idx]
        points[a:b] = np.einsum("nji,nj->ni", poses[s:e, :3, :3][idx], local)

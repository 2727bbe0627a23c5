"""Small vectorised helpers shared by every stage: SE(3) (ENU world, x-forward vehicle) and
point clouds (transforms, extents, height grids)."""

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
    if not len(positions):
        return 0.0
    return float(np.linalg.norm(np.diff(positions, axis=0), axis=1).sum())


def travelled(positions: np.ndarray) -> np.ndarray:
    """Distance travelled along a polyline (P, 3) up to each vertex (P,), from 0."""
    steps = np.linalg.norm(np.diff(positions, axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(steps)])


def world_to_vehicle_inplace(points: np.ndarray, poses: np.ndarray, offsets: np.ndarray,
                              chunk_pings: int = 1024) -> None:
    """p_vehicle = R^T (p_world - t), per ping, in blocks to bound temporary memory (each
    sounding's rotation repeated, then one batched (1, 3) x (3, 3) product: 2.6x an einsum
    over gathered rotations, the same numbers)."""
    counts = np.diff(offsets)
    for s in range(0, len(poses), chunk_pings):
        e = min(s + chunk_pings, len(poses))
        block = points[offsets[s]:offsets[e]]
        block -= np.repeat(poses[s:e, :3, 3], counts[s:e], axis=0)
        R = np.repeat(poses[s:e, :3, :3], counts[s:e], axis=0)
        block[:] = np.matmul(block[:, None, :], R)[:, 0]


def _hat(w: np.ndarray) -> np.ndarray:
    """Skew matrices (..., 3, 3) of vectors (..., 3)."""
    W = np.zeros(w.shape[:-1] + (3, 3))
    W[..., 0, 1], W[..., 0, 2], W[..., 1, 2] = -w[..., 2], w[..., 1], -w[..., 0]
    W[..., 1, 0], W[..., 2, 0], W[..., 2, 1] = w[..., 2], -w[..., 1], w[..., 0]
    return W


def _left_jacobian_terms(theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(1 - cos t) / t^2 and (t - sin t) / t^3, with their series near t = 0."""
    small = theta < 1e-4
    t = np.where(small, 1.0, theta)
    a = np.where(small, 0.5 - theta**2 / 24, (1 - np.cos(t)) / t**2)
    b = np.where(small, 1 / 6 - theta**2 / 120, (t - np.sin(t)) / t**3)
    return a, b


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """Exp of twists (..., 6) = [w, v] (gtsam's order) -> poses (..., 4, 4)."""
    w, v = xi[..., :3], xi[..., 3:]
    theta = np.linalg.norm(w, axis=-1)
    W = _hat(w)
    a, b = _left_jacobian_terms(theta)
    small = theta < 1e-4
    t = np.where(small, 1.0, theta)
    s = np.where(small, 1 - theta**2 / 6, np.sin(t) / t)
    W2 = W @ W
    eye = np.eye(3)
    R = eye + s[..., None, None] * W + a[..., None, None] * W2
    V = eye + a[..., None, None] * W + b[..., None, None] * W2
    return make_poses(R, np.einsum("...ij,...j->...i", V, v))


def se3_log(T: np.ndarray) -> np.ndarray:
    """Log of poses (..., 4, 4) -> twists (..., 6) = [w, v]; rotations below pi."""
    from scipy.spatial.transform import Rotation

    shape = T.shape[:-2]
    w = Rotation.from_matrix(T[..., :3, :3].reshape(-1, 3, 3)).as_rotvec().reshape(shape + (3,))
    theta = np.linalg.norm(w, axis=-1)
    W = _hat(w)
    a, b = _left_jacobian_terms(theta)
    V = np.eye(3) + a[..., None, None] * W + b[..., None, None] * (W @ W)
    v = np.linalg.solve(V, T[..., :3, 3][..., None])[..., 0]
    return np.concatenate([w, v], axis=-1)


def transform(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 rigid transform to (N, 3) points."""
    return points @ T[:3, :3].T + T[:3, 3]


def extent(points: np.ndarray) -> np.ndarray:
    """(2, k): the least and greatest value of each column of (n, k) points, column by
    column (numpy's axis-0 reduction over so few columns runs 10x slower)."""
    cols = range(points.shape[1])
    return np.array([[points[:, c].min() for c in cols], [points[:, c].max() for c in cols]])


def height_grid(points: np.ndarray, origin: np.ndarray, cell_m: float,
                shape: tuple[int, int], first: np.ndarray | tuple[int, int] = (0, 0)
                ) -> tuple[np.ndarray, np.ndarray]:
    """Mean z per cell of the grid of `shape` whose cell (0, 0) is cell `first` of the lattice
    starting at `origin` (x, y), and the covered-cell mask."""
    i, j = (np.floor((points[:, c] - origin[c]) / cell_m).astype(np.int64) - first[c]
            for c in (0, 1))  # column by column: a whole survey's soundings come here
    ok = (i >= 0) & (i < shape[0]) & (j >= 0) & (j < shape[1])  # not np.all(axis=1): 10x slower
    flat, z = (i * shape[1] + j, points[:, 2]) if ok.all() else (i[ok] * shape[1] + j[ok],
                                                                  points[ok, 2])
    n = np.bincount(flat, minlength=shape[0] * shape[1]).reshape(shape)
    z = np.bincount(flat, weights=z, minlength=shape[0] * shape[1]).reshape(shape)
    mask = n > 0
    return np.where(mask, z / np.maximum(n, 1), 0.0), mask.astype(float)

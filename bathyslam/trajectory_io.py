"""TUM trajectory files (`t tx ty tz qx qy qz qw`, one line per pose), as evo reads them."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from bathyslam.errors import BathyslamError
from bathyslam.geometry import make_poses
from bathyslam.outputs import atomic_path


def write_tum(path: str | Path, t_s: np.ndarray, poses: np.ndarray) -> Path:
    """Write poses (P, 4, 4) at absolute times t_s (P,) atomically; quaternions xyzw."""
    q = Rotation.from_matrix(poses[:, :3, :3]).as_quat()  # x, y, z, w
    table = np.column_stack([t_s, poses[:, :3, 3], q])
    with atomic_path(path) as tmp:
        np.savetxt(tmp, table, fmt=["%.6f"] + ["%.6f"] * 3 + ["%.9f"] * 4)
    return Path(path)


def read_tum(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM file -> (t_s (P,), poses (P, 4, 4))."""
    try:
        table = np.loadtxt(path, ndmin=2, comments="#")
    except (OSError, ValueError) as err:
        raise BathyslamError(f"{path}: not a readable TUM trajectory ({err})") from None
    if table.shape[1] != 8:
        raise BathyslamError(f"{path}: TUM lines need 8 columns, found {table.shape[1]}")
    if not np.isfinite(table).all():
        raise BathyslamError(f"{path}: line {int(np.argmax(~np.isfinite(table).all(axis=1))) + 1}: "
                             "NaN or infinite value")
    norm = np.linalg.norm(table[:, 4:8], axis=1)
    if np.any(norm < 1e-6):
        raise BathyslamError(f"{path}: line {int(np.argmax(norm < 1e-6)) + 1}: zero quaternion")
    R = Rotation.from_quat(table[:, 4:8] / norm[:, None]).as_matrix()
    return table[:, 0], make_poses(R, table[:, 1:4])

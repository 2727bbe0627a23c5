"""Trajectory error against ground truth: ATE and RPE (as evo computes them, no alignment:
estimate and truth share the frame of the first pose)."""

from __future__ import annotations

import numpy as np

from bathyslam.geometry import se3_log


def ate(estimate: np.ndarray, truth: np.ndarray) -> dict:
    """Absolute trajectory error of positions: RMSE, mean and max (m)."""
    err = np.linalg.norm(estimate[:, :3, 3] - truth[:, :3, 3], axis=1)
    return {"ate_rmse_m": float(np.sqrt(np.mean(err**2))), "ate_mean_m": float(err.mean()),
            "ate_max_m": float(err.max())}


def rpe(estimate: np.ndarray, truth: np.ndarray, distance_m: np.ndarray, delta_m: float) -> dict:
    """Relative pose error over every ping pair `delta_m` of track apart: translation RMSE
    (m) and mean rotation error (deg) of (T_true_i^-1 T_true_j)^-1 (T_est_i^-1 T_est_j)."""
    i = np.arange(len(distance_m))
    j = np.searchsorted(distance_m, distance_m + delta_m)
    ok = j < len(distance_m)
    i, j = i[ok], j[ok]
    if len(i) == 0:
        return {"rpe_delta_m": delta_m, "rpe_trans_rmse_m": float("nan"),
                "rpe_rot_mean_deg": float("nan")}
    rel_est = np.linalg.solve(estimate[i], estimate[j])
    rel_true = np.linalg.solve(truth[i], truth[j])
    E = np.linalg.solve(rel_true, rel_est)
    rot = np.degrees(np.linalg.norm(se3_log(E)[:, :3], axis=1))
    return {"rpe_delta_m": delta_m,
            "rpe_trans_rmse_m": float(np.sqrt(np.mean(np.sum(E[:, :3, 3] ** 2, axis=1)))),
            "rpe_rot_mean_deg": float(rot.mean())}


def trajectory_metrics(estimate: np.ndarray, truth: np.ndarray, distance_m: np.ndarray,
                       delta_m: float) -> dict:
    """ATE and RPE together."""
    return {**ate(estimate, truth), **rpe(estimate, truth, distance_m, delta_m)}

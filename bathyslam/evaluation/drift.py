"""Dead-reckoning drift against ground truth, as a percentage of distance travelled."""

from __future__ import annotations

import numpy as np

from bathyslam.geometry import matrix_to_euler, wrap_angle


def drift_metrics(estimate: np.ndarray, truth: np.ndarray, distance_m: np.ndarray) -> dict:
    """Position error (m, % of distance travelled) and heading error (deg) of poses.

    `final_drift_pct` is the last error over the total distance; `max_drift_pct` is the
    largest error over the distance travelled *so far*, with that distance floored at 10 %
    of the total so the first metres do not dominate.
    """
    err = np.linalg.norm(estimate[:, :3, 3] - truth[:, :3, 3], axis=1)
    length = max(float(distance_m[-1]), 1e-9)
    so_far = np.maximum(distance_m, 0.1 * length)
    _, _, yaw_est = matrix_to_euler(estimate[:, :3, :3])
    _, _, yaw_true = matrix_to_euler(truth[:, :3, :3])
    heading = np.degrees(np.abs(wrap_angle(yaw_est - yaw_true)))
    return {
        "final_error_m": float(err[-1]),
        "max_error_m": float(err.max()),
        "final_drift_pct": 100.0 * float(err[-1]) / length,
        "max_drift_pct": 100.0 * float(np.max(err / so_far)),
        "heading_error_mean_deg": float(heading.mean()),
        "heading_error_max_deg": float(heading.max()),
    }

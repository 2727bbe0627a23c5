"""loops.csv: one row per scored candidate pair, with its verification when it had one."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from bathyslam.geometry import matrix_to_euler
from bathyslam.outputs import atomic_path
from bathyslam.pcss.detector import ScoredPair
from bathyslam.pcss.features import MAP_NAMES
from bathyslam.registration import Verification
from bathyslam.submaps import Keyframe

HEADER = ["query_kf", "match_kf", "query_ping", "match_ping", "gamma", *MAP_NAMES,
          "dr_distance_m", "true_distance_m", "label", "decision", "reason", "icp_overlap",
          "icp_fitness", "icp_rmse_m", "correction_m", "degenerate_dirs", "rel_x_m", "rel_y_m",
          "rel_z_m", "rel_roll_deg", "rel_pitch_deg", "rel_yaw_deg", "true_pose_error_m",
          "robust_weight"]
_LABELS = {1: "positive", 0: "negative", -1: "ignored"}


def _fmt(x: float, digits: int = 3) -> str:
    return "" if x is None or not np.isfinite(x) else f"{x:.{digits}f}"


def write_loops_csv(path: Path, pairs: list[ScoredPair], keyframes: list[Keyframe],
                    true_distance_m: np.ndarray | None = None, labels: np.ndarray | None = None,
                    verifications: dict[int, Verification] | None = None,
                    pose_errors_m: dict[int, float] | None = None,
                    weights: dict[int, float] | None = None) -> Path:
    """Write every scored pair. decision: "no loop" (Gamma at or below gamma), "loop" (not
    verified: verification off or over `max_per_query`), "accepted" or "rejected" with the
    reason; label 1/0/-1 by the paper's protocol when there is truth; the relative pose is
    the measured T_match^-1 T_query; true_pose_error_m is its translation error."""
    verifications, pose_errors_m, weights = verifications or {}, pose_errors_m or {}, weights or {}
    with atomic_path(path) as tmp, open(tmp, "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(HEADER)
        for n, p in enumerate(pairs):
            row = [p.query, p.match, keyframes[p.query].ping, keyframes[p.match].ping,
                   f"{p.similarity.gamma:.6f}", *(f"{v:.6f}" for v in p.similarity.S),
                   f"{p.dr_distance_m:.3f}",
                   _fmt(true_distance_m[n]) if true_distance_m is not None else "",
                   _LABELS[int(labels[n])] if labels is not None else ""]
            v = verifications.get(n)
            if v is None:
                row += ["loop" if p.is_loop else "no loop"]
                row += [""] * (len(HEADER) - len(row))
            else:
                roll, pitch, yaw = (np.degrees(a) for a in matrix_to_euler(v.T[:3, :3]))
                row += ["accepted" if v.accepted else "rejected", v.reason, _fmt(v.overlap),
                        _fmt(v.fitness), _fmt(v.rmse_m, 4), _fmt(v.correction_m), v.degenerate,
                        *(_fmt(x) for x in v.T[:3, 3]), _fmt(roll), _fmt(pitch), _fmt(yaw),
                        _fmt(pose_errors_m.get(n)), _fmt(weights.get(n))]
            writer.writerow(row)
    return path

"""loops.csv: one row per loop record (every scored pair), with its verification when it
had one and, with truth, the evaluator's columns."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from bathyslam.evaluation.evaluator import LoopTruth
from bathyslam.geometry import matrix_to_euler
from bathyslam.loops import LoopRecord
from bathyslam.outputs import atomic_path
from bathyslam.pcss.features import MAP_NAMES

HEADER = ["query_kf", "match_kf", "query_ping", "match_ping", "gamma", *MAP_NAMES,
          "distance_m", "gate_m", "dr_distance_m", "true_distance_m", "label", "decision",
          "reason", "icp_overlap", "icp_fitness", "icp_rmse_m", "correction_m", "degenerate_dirs",
          "rel_x_m", "rel_y_m", "rel_z_m", "rel_roll_deg", "rel_pitch_deg", "rel_yaw_deg",
          "true_pose_error_m", "robust_weight", "place_score", "past_gate"]
_LABELS = {1: "positive", 0: "negative", -1: "ignored"}


def _fmt(x: float | None, digits: int = 3) -> str:
    return "" if x is None or not np.isfinite(x) else f"{x:.{digits}f}"


def write_loops_csv(path: Path, records: tuple[LoopRecord, ...] | list[LoopRecord],
                    truth: LoopTruth | None = None) -> Path:
    """Every record. decision: its verdict ("no loop", "not verified", "rejected",
    "accepted", "dropped") with the reason; distance_m is the keyframes' distance in the
    estimate the search used, gate_m what the gate allowed; label 1/0/-1 by the paper's
    protocol when there is truth; the relative pose is the measured T_match^-1 T_query,
    true_pose_error_m its translation error; place_score is set on the place search's
    proposals, past_gate (yes / no) on those says whether it found them past the detector's
    gate."""
    with atomic_path(path) as tmp, open(tmp, "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(HEADER)
        for n, r in enumerate(records):
            row = [r.query, r.match, r.query_ping, r.match_ping, f"{r.similarity.gamma:.6f}",
                   *(f"{v:.6f}" for v in r.similarity.S), _fmt(r.distance_m), _fmt(r.gate_m),
                   _fmt(r.dr_distance_m),
                   _fmt(truth.true_distance_m[n]) if truth is not None else "",
                   _LABELS[int(truth.labels[n])] if truth is not None else "",
                   r.verdict, r.reason]
            v = r.verification
            if v is None:
                row += [""] * (len(HEADER) - len(row) - 2)
            else:
                roll, pitch, yaw = (np.degrees(a) for a in matrix_to_euler(v.T[:3, :3]))
                row += [_fmt(v.overlap), _fmt(v.fitness), _fmt(v.rmse_m, 4), _fmt(v.correction_m),
                        v.degenerate, *(_fmt(x) for x in v.T[:3, 3]), _fmt(roll), _fmt(pitch),
                        _fmt(yaw), _fmt(truth.pose_error_m[n]) if truth is not None else "",
                        _fmt(r.weight)]
            past = "" if r.place_score is None else ("yes" if r.past_gate else "no")
            writer.writerow(row + [_fmt(r.place_score), past])
    return path

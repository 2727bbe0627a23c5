"""The evaluation's statistics as frozen values: DR's drift, the loops against truth, the
paper's protocol and the trajectories' errors. `RunEvaluator` returns them, the run keeps
one `EvaluationStats`, report.json's `evaluation` is written from it (`entry`) and
`report.RunReport` reads it back."""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any


class Metrics:
    """A group of metrics; `entry` is its report.json form: nested groups by theirs, and a
    field left at its default of None (not computed) left out."""

    def entry(self) -> dict[str, Any]:
        out = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if value is None and f.default is None:
                continue
            out[f.name] = value.entry() if isinstance(value, Metrics) else value
        return out


@dataclass(frozen=True)
class DriftStats(Metrics):
    """Dead reckoning against truth (`drift.drift_metrics`)."""

    final_error_m: float
    max_error_m: float
    final_drift_pct: float
    max_drift_pct: float
    heading_error_mean_deg: float
    heading_error_max_deg: float


@dataclass(frozen=True)
class DetectorScore(Metrics):
    """Scores against labels (`loops.evaluate`): AP, and at the threshold; only the counts
    and a NaN AP where there is no positive."""

    pairs: int
    positives: int
    negatives: int
    ap: float
    precision_at_threshold: float | None = None
    recall_at_threshold: float | None = None
    best_f1: float | None = None
    best_f1_threshold: float | None = None


@dataclass(frozen=True)
class LoopTruthSummary(Metrics):
    """A set of loops against truth: labels, precision, pose errors."""

    positive: int
    negative: int
    precision: float | None  # None: no labelled loop
    pose_error_median_m: float
    pose_error_max_m: float
    error_over_0p1d: int


@dataclass(frozen=True)
class LoopStats(Metrics):
    """The detector's candidates scored, and the loops verification accepted and the graph
    kept (None: none)."""

    candidates: DetectorScore
    verified: LoopTruthSummary | None = None
    kept: LoopTruthSummary | None = None


@dataclass(frozen=True)
class TrajectoryStats(Metrics):
    """ATE and RPE of every ping's pose (`trajectory.trajectory_metrics`)."""

    ate_rmse_m: float
    ate_mean_m: float
    ate_max_m: float
    rpe_delta_m: float
    rpe_trans_rmse_m: float
    rpe_rot_mean_deg: float


@dataclass(frozen=True)
class EvaluationStats(Metrics):
    """What the evaluation found, each part None until (or unless) computed."""

    navigation: DriftStats | None = None
    loops: LoopStats | None = None
    paper_protocol: DetectorScore | None = None
    position_free_protocol: DetectorScore | None = None
    dr: TrajectoryStats | None = None
    optimised: TrajectoryStats | None = None
    keyframe_ate_rmse_m: float | None = None

    @property
    def empty(self) -> bool:
        return all(getattr(self, f.name) is None for f in fields(self))


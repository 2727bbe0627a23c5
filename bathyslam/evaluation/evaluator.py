"""A run scored against ground truth, outside the SLAM core: it reads the core's loop records
and poses, never feeds them. Without truth it is not built at all.

Loops: each record's true keyframe distance, the paper's label (1 / 0 / -1 ignored) and,
for registered pairs, the translation error of the measured relative pose; the candidates'
AP; the precision and pose errors of the loops verification accepted and the graph kept.
The paper's balanced protocol (DR frame and position-free) on the core's feature maps.
Trajectories: ATE / RPE of DR and the optimised poses, DR drift.
"""

from __future__ import annotations

import uuid
from dataclasses import dataclass, replace

import numpy as np

from bathyslam.compute import Executor
from bathyslam.config import BathySlamConfig
from bathyslam.evaluation.drift import drift_metrics
from bathyslam.evaluation.loops import (balanced_pairs, evaluate, pair_labels,
                                        position_free_scores)
from bathyslam.evaluation.stats import (DetectorScore, DriftStats, EvaluationStats, LoopStats,
                                        LoopTruthSummary, TrajectoryStats)
from bathyslam.evaluation.trajectory import ate, trajectory_metrics
from bathyslam.loops import LoopRecord
from bathyslam.pcss.detector import score_pairs
from bathyslam.pcss.features import FeatureMaps

Curves = dict[str, tuple[np.ndarray, np.ndarray]]


@dataclass(frozen=True)
class LoopTruth:
    """Per loop record (same order): true keyframe distance, label, pose error (NaN where
    the pair was not registered)."""

    true_distance_m: np.ndarray
    labels: np.ndarray
    pose_error_m: np.ndarray


class RunEvaluator:
    """Truth for one survey: per-ping true poses and the keyframes' pings."""

    def __init__(self, config: BathySlamConfig, truth: np.ndarray, keyframe_pings: np.ndarray
                 ) -> None:
        self.config, self.truth = config, truth
        self.pings = np.asarray(keyframe_pings, dtype=np.int64)
        self.d = config.submaps.crop_half_size_m

    def drift(self, dr_poses: np.ndarray, distance_m: np.ndarray) -> DriftStats:
        return DriftStats(**drift_metrics(dr_poses, self.truth, distance_m))

    def loop_truth(self, records: tuple[LoopRecord, ...] | list[LoopRecord]) -> LoopTruth:
        xy = self.truth[self.pings, :2, 3]
        q = np.array([r.query for r in records], dtype=np.int64)
        m = np.array([r.match for r in records], dtype=np.int64)
        dist = np.linalg.norm(xy[q] - xy[m], axis=1)
        error = np.full(len(records), np.nan)
        for n, r in enumerate(records):
            v = r.verification
            if v is not None and np.isfinite(v.rmse_m):
                true_T = np.linalg.solve(self.truth[r.match_ping], self.truth[r.query_ping])
                error[n] = float(np.linalg.norm(np.linalg.solve(true_T, v.T)[:3, 3]))
        return LoopTruth(true_distance_m=dist, labels=pair_labels(dist, self.d), pose_error_m=error)

    def loops(self, records: tuple[LoopRecord, ...] | list[LoopRecord], truth: LoopTruth
              ) -> LoopStats | None:
        """Candidate AP, and precision / pose errors of the loops verification accepted
        and of those the graph kept (None: no loop record)."""
        if not records:
            return None
        scores = np.array([r.similarity.gamma for r in records])
        found = {}
        for name, verdicts in (("verified", ("accepted", "dropped")), ("kept", ("accepted",))):
            idx = np.array([n for n, r in enumerate(records) if r.verdict in verdicts], dtype=int)
            if len(idx):
                found[name] = self._accepted(truth.labels[idx], truth.pose_error_m[idx])
        return LoopStats(candidates=DetectorScore(**evaluate(
            scores, truth.labels, self.config.pcss.score_threshold)), **found)

    def _accepted(self, lab: np.ndarray, err: np.ndarray) -> LoopTruthSummary:
        return LoopTruthSummary(
            positive=int(np.sum(lab == 1)), negative=int(np.sum(lab == 0)),
            precision=float(np.mean(lab[lab >= 0] == 1)) if np.any(lab >= 0) else None,
            pose_error_median_m=float(np.nanmedian(err)), pose_error_max_m=float(np.nanmax(err)),
            error_over_0p1d=int(np.sum(err > 0.1 * self.d)))

    def protocol(self, features: list[FeatureMaps], positions: np.ndarray, pool: Executor,
                 progress=None) -> tuple[tuple[DetectorScore, DetectorScore] | None, Curves]:
        """The paper's balanced pairs scored in the DR frame and position-free: their scores
        (None: no such pair), and the PR curves."""
        cfg = self.config.pcss
        rng = np.random.default_rng([self.config.seed, 8])
        pairs, labels = balanced_pairs(self.truth[self.pings, :2, 3], self.pings, self.d,
                                       cfg.exclude_recent_pings, rng)
        if not len(pairs):
            return None, {}
        key = uuid.uuid4().hex  # these maps' name in the executor's shared data: sent once
        paper = score_pairs(pairs, features, cfg, pool, progress, shared_as=key).sum(axis=1)
        free = position_free_scores(features, positions, pairs, cfg, pool, shared_as=key)
        return ((DetectorScore(**evaluate(paper, labels, cfg.score_threshold)),
                 DetectorScore(**evaluate(free, labels, cfg.score_threshold))),
                {"paper protocol": (paper, labels), "position-free protocol": (free, labels)})

    def ate_rmse_m(self, poses: np.ndarray) -> float:
        """The absolute trajectory error (RMSE, m) of every ping's pose."""
        return ate(poses, self.truth)["ate_rmse_m"]

    def trajectories(self, stats: EvaluationStats, dr_poses: np.ndarray, poses: np.ndarray,
                     distance_m: np.ndarray, keyframe_poses: np.ndarray) -> EvaluationStats:
        """`stats` with DR's and the optimised poses' ATE and RPE (RPE over ten keyframe
        spacings), and the keyframes' ATE."""
        delta = 10 * self.config.submaps.keyframe_spacing_m

        def metrics(estimate: np.ndarray) -> TrajectoryStats:
            return TrajectoryStats(**trajectory_metrics(estimate, self.truth, distance_m, delta))

        keyframes = (ate(keyframe_poses, self.truth[self.pings])["ate_rmse_m"]
                     if len(keyframe_poses) else None)
        return replace(stats, dr=metrics(dr_poses), optimised=metrics(poses),
                       keyframe_ate_rmse_m=keyframes)

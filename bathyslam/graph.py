"""The pose graph (DESIGN.md, Pose graph): keyframe poses in gtsam, solved by iSAM2.

A prior on the first keyframe, BetweenFactorPose3 odometry with the DR relative covariance,
and BetweenFactorPose3 loop factors under a robust kernel (Cauchy by default). iSAM2 is
updated keyframe by keyframe in survey order, each loop entering when its later keyframe
does, as an online system would; an optional batch solve (Levenberg-Marquardt, or GNC)
polishes the result. Loops whose robust weight at the solution falls below `reject_weight` (they
disagree with the odometry and the other loops) are dropped and the graph solved once more.
Covariances are in gtsam's Pose3 tangent order [rot, trans].
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bathyslam.config import GraphConfig
from bathyslam.errors import BathyslamError
from bathyslam.outputs import atomic_path


@dataclass(frozen=True)
class Edge:
    """A relative-pose measurement T_i^-1 T_j between keyframes i < j, covariance in frame j."""

    i: int
    j: int
    T: np.ndarray  # (4, 4)
    covariance: np.ndarray  # (6, 6) [rot, trans]


@dataclass(frozen=True)
class GraphResult:
    """Optimised keyframe poses and how the solve went."""

    poses: np.ndarray  # (K, 4, 4) T_world_vehicle
    online_poses: np.ndarray  # (K, 4, 4) iSAM2's estimate before the batch solve
    initial_error: float  # graph error at the DR poses
    final_error: float
    loop_weights: np.ndarray  # (L,) robust weight of each loop at the solution (1 = trusted)
    kept: np.ndarray  # (L,) False for loops dropped for a weight below `reject_weight`


def clean_pose(T: np.ndarray):
    """gtsam Pose3 from a 4x4 matrix, rotation re-orthonormalised (Pose3 does not)."""
    import gtsam

    U, _, Vt = np.linalg.svd(T[:3, :3])
    R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    return gtsam.Pose3(gtsam.Rot3(R), np.asarray(T[:3, 3], dtype=float))


def odometry_edges(poses: np.ndarray, pings: np.ndarray, relative_covariance,
                   cfg: GraphConfig) -> list[Edge]:
    """DR relative poses between consecutive keyframes, covariances floored so that the
    rotation and translation sigmas never drop below `odometry_sigma_floor_*`."""
    floor = np.diag([np.radians(cfg.odometry_sigma_floor_deg) ** 2] * 3
                    + [cfg.odometry_sigma_floor_m**2] * 3)
    edges = []
    for k in range(1, len(pings)):
        T = np.linalg.solve(poses[k - 1], poses[k])
        edges.append(Edge(k - 1, k, T, relative_covariance(int(pings[k - 1]), int(pings[k])) + floor))
    return edges


def _noise(cov: np.ndarray, cfg: GraphConfig | None):
    """Gaussian model of `cov`, wrapped in the configured robust kernel when cfg is given."""
    import gtsam

    base = gtsam.noiseModel.Gaussian.Covariance(np.asarray(cov, dtype=float))
    if cfg is None or cfg.robust_kernel == "none":
        return base
    estimator = {"cauchy": gtsam.noiseModel.mEstimator.Cauchy,
                 "huber": gtsam.noiseModel.mEstimator.Huber}[cfg.robust_kernel]
    return gtsam.noiseModel.Robust.Create(estimator.Create(cfg.kernel_width), base)


def _factor(edge: Edge, robust: GraphConfig | None):
    import gtsam
    from gtsam.symbol_shorthand import X

    return gtsam.BetweenFactorPose3(X(edge.i), X(edge.j), clean_pose(edge.T),
                                    _noise(edge.covariance, robust))


def _prior(pose: np.ndarray, cfg: GraphConfig):
    import gtsam
    from gtsam.symbol_shorthand import X

    sig = np.array([np.radians(cfg.prior_sigma_deg)] * 3 + [cfg.prior_sigma_m] * 3)
    return gtsam.PriorFactorPose3(X(0), clean_pose(pose), gtsam.noiseModel.Diagonal.Sigmas(sig))


def _poses(values, n: int) -> np.ndarray:
    from gtsam.symbol_shorthand import X

    return np.array([values.atPose3(X(k)).matrix() for k in range(n)])


def optimise(initial: np.ndarray, odometry: list[Edge], loops: list[Edge],
             cfg: GraphConfig) -> GraphResult:
    """iSAM2 over the keyframes in survey order, then the optional batch solve; gtsam's
    errors on an ill-posed graph become one-line `BathyslamError`s."""
    try:
        return _optimise(initial, odometry, loops, cfg)
    except RuntimeError as err:
        lines = [line for line in str(err).splitlines() if line.strip()]
        raise BathyslamError(f"pose graph: gtsam could not solve it ({' '.join(lines[:2])})") from None


def _optimise(initial: np.ndarray, odometry: list[Edge], loops: list[Edge],
              cfg: GraphConfig) -> GraphResult:
    import gtsam
    from gtsam.symbol_shorthand import X

    n = len(initial)
    if n == 0:  # no keyframes (a survey too short or too sparse): nothing to solve
        none = np.zeros((0, 4, 4))
        return GraphResult(none, none, 0.0, 0.0, np.zeros(0), np.zeros(0, dtype=bool))
    by_later: dict[int, list[Edge]] = {}
    for e in loops:
        by_later.setdefault(e.j, []).append(e)
    params = gtsam.ISAM2Params()
    params.setRelinearizeThreshold(cfg.relinearize_threshold)
    params.relinearizeSkip = 1
    params.setFactorization("QR")  # Cholesky met "indeterminate system" on DR chains; QR did not
    isam = gtsam.ISAM2(params)
    full = gtsam.NonlinearFactorGraph()
    dr_values = gtsam.Values()
    estimate = None
    for k in range(n):
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        if k == 0:
            graph.add(_prior(initial[0], cfg))
            guess = clean_pose(initial[0])
        else:
            graph.add(_factor(odometry[k - 1], None))
            guess = estimate.atPose3(X(k - 1)).compose(clean_pose(odometry[k - 1].T))
        for e in by_later.get(k, ()):
            graph.add(_factor(e, cfg))
        values.insert(X(k), guess)
        dr_values.insert(X(k), clean_pose(initial[k]))
        isam.update(graph, values)
        estimate = isam.calculateEstimate()
        full.push_back(graph)
    online = estimate
    if cfg.batch == "lm":
        estimate = gtsam.LevenbergMarquardtOptimizer(full, online, gtsam.LevenbergMarquardtParams()
                                                     ).optimize()
    elif cfg.batch == "gnc":
        estimate = _gnc(initial, odometry, loops, online, cfg)
    weights = np.array([_weight(_factor(e, cfg), estimate, cfg) for e in loops])
    kept = weights >= cfg.reject_weight
    if not kept.all():  # drop the loops the solution disowns and solve once more without them
        full = gtsam.NonlinearFactorGraph()
        full.add(_prior(initial[0], cfg))
        for e in odometry:
            full.add(_factor(e, None))
        for e in (e for e, k in zip(loops, kept) if k):
            full.add(_factor(e, cfg))
        estimate = gtsam.LevenbergMarquardtOptimizer(full, estimate,
                                                     gtsam.LevenbergMarquardtParams()).optimize()
        weights = np.where(kept, [_weight(_factor(e, cfg), estimate, cfg) for e in loops], weights)
    return GraphResult(poses=_poses(estimate, n), online_poses=_poses(online, n),
                       initial_error=float(full.error(dr_values)),
                       final_error=float(full.error(estimate)), loop_weights=weights, kept=kept)


def _gnc(initial, odometry, loops, start, cfg: GraphConfig):
    """Graduated non-convexity over Gaussian loops; prior and odometry are known inliers."""
    import gtsam

    graph = gtsam.NonlinearFactorGraph()
    graph.add(_prior(initial[0], cfg))
    for e in odometry:
        graph.add(_factor(e, None))
    for e in loops:
        graph.add(_factor(e, None))
    params = gtsam.GncLMParams()
    params.setKnownInliers(list(range(1 + len(odometry))))
    return gtsam.GncLMOptimizer(graph, start, params).optimize()


def _weight(factor, values, cfg: GraphConfig) -> float:
    """Robust weight of a loop factor at `values` (1 for a plain Gaussian)."""
    if cfg.robust_kernel == "none":
        return 1.0
    model = factor.noiseModel()
    whitened = float(np.linalg.norm(model.noise().whiten(factor.unwhitenedError(values))))
    return float(model.robust().weight(whitened))


def write_g2o(path: Path, odometry: list[Edge], loops: list[Edge], poses: np.ndarray) -> Path:
    """graph.g2o with the base Gaussians (gtsam.writeG2o rejects robust models; it also
    drops the prior and writes keys as bare indices)."""
    import gtsam
    from gtsam.symbol_shorthand import X

    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    for e in [*odometry, *loops]:
        graph.add(_factor(e, None))
    for k, T in enumerate(poses):
        values.insert(X(k), clean_pose(T))
    with atomic_path(path) as tmp:
        gtsam.writeG2o(graph, values, str(tmp))
    return path

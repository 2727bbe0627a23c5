"""The heading error as states of the batch graph: the yaw's Jacobian, the Laplace evidence
against the exact marginal likelihood, and the model the evidence keeps for a wandering bias
(its start) and for a compass (its deviation fitted out)."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from bathyslam.config import GraphConfig
from bathyslam.evaluation.trajectory import ate
from bathyslam.geometry import euler_to_matrix, make_poses, wrap_angle
from bathyslam.batch import BatchModel
from bathyslam.graph import Edge, optimise
from bathyslam.heading import (HeadingModel, HeadingTrack, laplace_evidence, log_normaliser,
                               yaw_jacobians)


def test_yaw_jacobians_match_the_retraction():
    rng = np.random.default_rng(0)
    R = euler_to_matrix(rng.normal(0, 0.05, 20), rng.normal(0, 0.05, 20), rng.uniform(-3, 3, 20))
    J = yaw_jacobians(R)
    for k in range(20):
        pose = gtsam.Pose3(gtsam.Rot3(R[k]), np.zeros(3))
        xi = rng.normal(0, 1e-5, 6)
        moved = pose.retract(xi).rotation().matrix()
        dyaw = wrap_angle(np.arctan2(moved[1, 0], moved[0, 0]) - np.arctan2(R[k, 1, 0], R[k, 0, 0]))
        assert dyaw == pytest.approx(J[k] @ xi, abs=5e-10)  # to second order
    assert np.all(J[:, 3:] == 0)


def test_laplace_evidence_is_the_marginal_likelihood_of_a_linear_graph():
    """A random walk (prior sigma s0, steps sigma q) measured with white noise (sigma w): the
    evidence plus n/2 log(2 pi) is the log density of the measurements, N(0, S), S the walk's
    covariance plus w^2 I, computed densely."""
    from gtsam.symbol_shorthand import B

    rng = np.random.default_rng(1)
    n, s0, q, w = 12, 0.3, 0.2, 0.1
    m = np.cumsum(rng.normal(0, q, n)) + rng.normal(0, w, n)
    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.PriorFactorDouble(B(0), 0.0, gtsam.noiseModel.Isotropic.Sigma(1, s0)))
    for k in range(1, n):
        graph.add(gtsam.BetweenFactorDouble(B(k - 1), B(k), 0.0,
                                            gtsam.noiseModel.Isotropic.Sigma(1, q)))
    for k in range(n):
        graph.add(gtsam.PriorFactorDouble(B(k), m[k], gtsam.noiseModel.Isotropic.Sigma(1, w)))
    values = gtsam.Values()
    for k in range(n):
        values.insert(B(k), 0.0)
    values = gtsam.LevenbergMarquardtOptimizer(graph, values,
                                               gtsam.LevenbergMarquardtParams()).optimize()
    normaliser = np.log(s0) + (n - 1) * np.log(q) + n * np.log(w)
    steps = np.arange(n)
    S = s0**2 + q**2 * np.minimum.outer(steps, steps) + w**2 * np.eye(n)
    gauss = n / 2 * np.log(2 * np.pi)
    exact = -0.5 * m @ np.linalg.solve(S, m) - 0.5 * np.linalg.slogdet(S)[1] - gauss
    assert laplace_evidence(graph, values, normaliser) - gauss == pytest.approx(exact, abs=1e-9)


def _poses(yaw: np.ndarray, xy: np.ndarray) -> np.ndarray:
    n = len(yaw)
    return make_poses(euler_to_matrix(np.zeros(n), np.zeros(n), yaw),
                      np.column_stack([xy, np.full(n, -30.0)]))


def _lawnmower(n_lines: int = 6, per_line: int = 20) -> tuple[np.ndarray, np.ndarray]:
    """Headings 0 and pi by turns, then a cross line at pi/2: yaw (K,) and xy (K, 2)."""
    yaw, xy = [], []
    for line in range(n_lines):
        along = np.arange(per_line) * 5.0
        yaw += [np.pi * (line % 2)] * per_line
        x = along if line % 2 == 0 else along[::-1]
        xy += [np.column_stack([x, np.full(per_line, 20.0 * line)])]
    yaw += [np.pi / 2] * per_line
    xy += [np.column_stack([np.full(per_line, 40.0), np.arange(per_line) * 5.0])]
    return np.array(yaw), np.concatenate(xy)


def _survey(error: np.ndarray):
    """Truth on the lawnmower, DR whose heading errs by `error` (K,) and whose track follows
    it, odometry and loops at the true relative poses between nearby keyframes of other
    lines, and the batch model with heading states (stated: 1 deg at the start)."""
    yaw, xy = _lawnmower()
    truth = _poses(yaw, xy)
    steps = np.diff(xy, axis=0)
    c, s = np.cos(error[:-1]), np.sin(error[:-1])
    drift = np.column_stack([c * steps[:, 0] - s * steps[:, 1], s * steps[:, 0] + c * steps[:, 1]])
    dr = _poses(yaw + error, np.vstack([xy[:1], xy[0] + np.cumsum(drift, axis=0)]))
    cov = np.diag([1e-6, 1e-6, 1e-5, 1e-4, 1e-4, 1e-4])
    odometry = [Edge(k - 1, k, np.linalg.solve(dr[k - 1], dr[k]), cov) for k in range(1, len(dr))]
    loops = [Edge(i, j, np.linalg.solve(truth[i], truth[j]), cov * 0.01)
             for i in range(0, len(xy), 3) for j in range(i + 10, len(xy), 2)
             if np.linalg.norm(xy[i] - xy[j]) < 22]
    free = cov.copy()
    free[2, 2] = 1.0  # the relative yaw is the heading states'
    distance = np.r_[0.0, np.cumsum(np.linalg.norm(steps, axis=1))]
    batch = BatchModel(covariances=(free,) * len(odometry), directions=dr[:, :2, 0],
                       distances_m=distance, calibration=None, track=HeadingTrack.of(dr, distance),
                       heading=HeadingModel(start_rad=np.radians(1.0),
                                            walk_rad2_per_m=np.radians(1.0) ** 2 * 0.02e-3,
                                            white_rad=np.radians(0.1)),
                       deviation_rad=np.radians(1.0))
    return truth, dr, odometry, loops, batch


def _heading_error(poses: np.ndarray, truth: np.ndarray) -> np.ndarray:
    return wrap_angle(np.arctan2(poses[:, 1, 0], poses[:, 0, 0])
                      - np.arctan2(truth[:, 1, 0], truth[:, 0, 0]))


def test_a_wandering_bias_keeps_its_calibrated_start():
    """DR's heading error a random walk from 0 at the start (a gyro's): the evidence keeps no
    deviation, the solution keeps the start's heading; the compass's assumption (deviation,
    no walk) turns the whole solution by the walk's mean and misplaces it."""
    yaw, _ = _lawnmower()
    error = np.cumsum(np.r_[0.0, np.random.default_rng(2).normal(0, 0.004, len(yaw) - 1)])
    truth, dr, odometry, loops, batch = _survey(error)
    auto = optimise(dr, odometry, loops, GraphConfig(), batch=batch)
    compass = optimise(dr, odometry, loops, GraphConfig(heading_model="compass"), batch=batch)
    assert auto.heading.model.deviation_rad == 0
    assert abs(np.mean(_heading_error(auto.poses, truth))) < 0.1 * abs(np.mean(error))
    assert compass.heading.model.deviation_rad > 0
    a_auto = ate(auto.poses, truth)["ate_rmse_m"]
    a_compass = ate(compass.poses, truth)["ate_rmse_m"]
    assert a_auto < 0.3 * a_compass
    # the states' error at the keyframes is DR's
    rms = np.sqrt(np.mean((auto.heading.error_rad - error) ** 2))
    assert rms < 0.2 * np.sqrt(np.mean(error**2))


def test_a_compass_deviation_is_fitted_out():
    """DR's heading error a compass deviation (0.01 cos psi + 0.004 sin psi): the evidence
    keeps the deviation and north is the headings' mean, not keyframe 0's reading, which a
    graph without heading states holds."""
    yaw, _ = _lawnmower()
    error = 0.01 * np.cos(yaw) + 0.004 * np.sin(yaw)
    truth, dr, odometry, loops, batch = _survey(error)
    auto = optimise(dr, odometry, loops, GraphConfig(), batch=batch)
    held = optimise(dr, odometry, loops, GraphConfig(heading_model="none"), batch=batch)
    assert auto.heading.model.deviation_rad > 0
    assert auto.heading.deviation_rad == pytest.approx((0.01, 0.004), abs=0.001)
    assert abs(np.mean(_heading_error(auto.poses, truth))) < 0.0005
    assert np.mean(_heading_error(held.poses, truth)) == pytest.approx(0.01, abs=0.001)
    assert ate(auto.poses, truth)["ate_rmse_m"] < 0.2 * ate(held.poses, truth)["ate_rmse_m"]


def test_the_models_normaliser_counts_every_factor():
    track = HeadingTrack.of(_poses(np.zeros(4), np.zeros((4, 2))),
                            np.array([0.0, 10.0, 20.0, 30.0]))
    m = HeadingModel(start_rad=0.02, walk_rad2_per_m=1e-6, white_rad=0.003, deviation_rad=0.01)
    want = 4 * np.log(0.003) + np.log(0.02) + 3 * np.log(np.sqrt(1e-5 + 1e-12)) + 2 * np.log(0.01)
    assert log_normaliser(m, track) == pytest.approx(want)

"""North from the compass: the fit against a plain least squares, the turn as a gauge change,
and the pose graph turned to it."""

from __future__ import annotations

import numpy as np
import pytest

from bathyslam.config import GraphConfig
from bathyslam.geometry import euler_to_matrix, make_poses, wrap_angle
from bathyslam.graph import Edge, optimise
from bathyslam.north import fit_north, turned


def _poses(yaw: np.ndarray, xy: np.ndarray, roll: float = 0.0) -> np.ndarray:
    n = len(yaw)
    return make_poses(euler_to_matrix(np.full(n, roll), np.zeros(n), yaw),
                      np.column_stack([xy, np.full(n, -30.0)]))


def _lawnmower(n_lines: int = 6, per_line: int = 20) -> tuple[np.ndarray, np.ndarray]:
    """Headings 0 and pi by turns, and a cross line at pi/2: yaw (K,) and xy (K, 2)."""
    yaw, xy = [], []
    for line in range(n_lines):
        along = np.arange(per_line) * 5.0
        yaw += [np.pi * (line % 2)] * per_line
        x = along if line % 2 == 0 else along[::-1]
        xy += [np.column_stack([x, np.full(per_line, 20.0 * line)])]
    yaw += [np.pi / 2] * per_line
    xy += [np.column_stack([np.full(per_line, 40.0), np.arange(per_line) * 5.0])]
    return np.array(yaw), np.concatenate(xy)


def test_fit_recovers_the_turn_and_the_deviation():
    yaw, xy = _lawnmower()
    rng = np.random.default_rng(3)
    yaw = yaw + rng.normal(0, 0.05, len(yaw))
    a, b, c = 0.012, -0.007, 0.004
    dr = _poses(yaw + a * np.cos(yaw) + b * np.sin(yaw), xy, roll=0.02)
    truth = _poses(yaw, xy, roll=0.02)
    solved = turned(truth, -c)  # the solution, c off north about keyframe 0
    fit = fit_north(solved, dr)
    # a, b from DR's psi, not the true one: the same to second order in the deviation
    assert fit.turn_rad == pytest.approx(c, abs=2e-4)
    assert fit.deviation_rad == pytest.approx((a, b), abs=2e-4)
    back = turned(solved, fit.turn_rad)
    assert np.abs(back[:, :3, 3] - truth[:, :3, 3]).max() < 0.01
    # brute force: the three columns at once, where the headings span both directions
    psi = np.arctan2(dr[:, 1, 0], dr[:, 0, 0])
    diff = wrap_angle(np.arctan2(solved[:, 1, 0], solved[:, 0, 0]) - psi)
    ref = np.linalg.lstsq(np.column_stack([np.ones_like(psi), -np.cos(psi), -np.sin(psi)]),
                          diff, rcond=None)[0]
    assert (fit.turn_rad, *fit.deviation_rad) == pytest.approx(tuple(ref), abs=1e-12)


def test_one_heading_gives_the_mean_difference():
    """Along one line the deviation is a constant, indistinguishable from the turn: no
    deviation is fitted and the turn is the mean difference, not half of it."""
    n = 30
    xy = np.column_stack([np.arange(n) * 5.0, np.zeros(n)])
    rng = np.random.default_rng(1)
    yaw = np.full(n, 0.3) + rng.normal(0, 0.01, n)  # a line's wander: cos, sin spread 0.01
    solved, dr = _poses(yaw + 0.002 + rng.normal(0, 0.001, n), xy), _poses(yaw - 0.003, xy)
    fit = fit_north(solved, dr)
    assert fit.turn_rad == pytest.approx(0.005, abs=0.0005)
    assert fit.deviation_rad == (0.0, 0.0)


def test_the_turn_is_a_change_of_gauge():
    yaw, xy = _lawnmower()
    P = _poses(yaw, xy, roll=0.05)
    Q = turned(P, 0.03)
    rel = lambda T: np.linalg.solve(T[:-1], T[1:])
    assert np.allclose(rel(Q), rel(P), atol=1e-12)
    assert np.allclose(Q[:, 2, 3], P[:, 2, 3]) and np.allclose(Q[0], P[0] @ np.linalg.solve(P[0], Q[0]))
    assert np.allclose(Q[0, :3, 3], P[0, :3, 3])
    assert np.allclose(Q[:, 2, :3], P[:, 2, :3])  # tilt: the body's up in the world
    assert np.allclose(np.arctan2(Q[:, 1, 0], Q[:, 0, 0]),
                       wrap_angle(np.arctan2(P[:, 1, 0], P[:, 0, 0]) - 0.03))


def test_graph_takes_north_from_the_whole_survey():
    """DR headings with a deviation (keyframe 0's heading 0.01 rad off), loops at the true
    relative poses: the graph holds the solution to keyframe 0's heading, turned off north
    by its deviation; with `compass_north` it is turned back, and its positions follow."""
    yaw, xy = _lawnmower()
    truth = _poses(yaw, xy)
    e = 0.01 * np.cos(yaw) + 0.004 * np.sin(yaw)
    steps = np.diff(xy, axis=0)
    c, s = np.cos(e[:-1]), np.sin(e[:-1])
    drift = np.column_stack([c * steps[:, 0] - s * steps[:, 1], s * steps[:, 0] + c * steps[:, 1]])
    dr = _poses(yaw + e, np.vstack([xy[:1], xy[0] + np.cumsum(drift, axis=0)]))
    cov = np.diag([1e-6] * 3 + [1e-4] * 3)
    odometry = [Edge(k - 1, k, np.linalg.solve(dr[k - 1], dr[k]), cov) for k in range(1, len(dr))]
    loops = [Edge(i, j, np.linalg.solve(truth[i], truth[j]), cov * 0.01)
             for i in range(0, len(xy), 3) for j in range(i + 10, len(xy), 2)
             if np.linalg.norm(xy[i] - xy[j]) < 22]
    error = {}
    for on in (False, True):
        res = optimise(dr, odometry, loops, GraphConfig(compass_north=on))
        assert (res.north is not None) == on
        error[on] = np.sqrt(np.mean(np.sum((res.poses[:, :2, 3] - xy) ** 2, axis=1)))
        turn = wrap_angle(np.arctan2(res.poses[:, 1, 0], res.poses[:, 0, 0]) - yaw).mean()
        if on:
            assert abs(turn) < 0.0005
        else:
            assert turn == pytest.approx(0.01, abs=0.001)  # keyframe 0's deviation
    assert error[True] < 0.2 * error[False]

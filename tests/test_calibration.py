"""The survey's calibration: the crops' distortion against crops made point by point, the
calibrated odometry against its definition, the Gauss-Newton estimate against the dense
least squares of a linear graph."""

from __future__ import annotations

import numpy as np
import pytest

from bathyslam.calibration import (Calibration, CalibrationPrior, corrected_loop, estimate,
                                   loop_distortion, sparse_system, track_directions)


def _rot(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@pytest.mark.parametrize("seed", range(6))
def test_loop_distortion_is_the_registration_of_crops_made_point_by_point(seed):
    """Two straight tracks through a shared patch of seabed; each crop places a point seen
    from ping t at f + (s I + m J)(p_t - p_k) + w (f - p_t), p_t the ping at the point's foot
    on its track: the translation that best aligns the two crops (the mean difference over
    the patch) is the true one t plus (s I + m J) b + w (t - b)."""
    rng = np.random.default_rng(seed)
    cal = Calibration(scale=rng.uniform(-0.03, 0.03), misalignment_rad=rng.uniform(-0.04, 0.04),
                      swath_scale=rng.uniform(-0.01, 0.01))
    w = cal.swath_scale
    D = cal.scale * np.eye(2) + cal.misalignment_rad * np.array([[0.0, -1.0], [1.0, 0.0]])
    centre = rng.uniform(-50, 50, 2)
    yaw_a, yaw_b = rng.uniform(-np.pi, np.pi, 2)
    u_a, u_b = _rot(yaw_a)[:2, 0], _rot(yaw_b)[:2, 0]
    # each keyframe up to 60 m from the patch, the patch symmetric about their midpoint
    p_a = centre + rng.uniform(-60, 60, 2)
    p_b = 2 * centre - p_a
    axis = np.linspace(-30, 30, 25)
    grid = np.stack(np.meshgrid(axis, axis), -1).reshape(-1, 2)
    f = centre + grid

    def crop(p_k, u):  # the points in the keyframe's (world-aligned) frame, distorted
        foot = p_k + np.outer((f - p_k) @ u, u)  # the ping that saw each point
        return (f - p_k) + (foot - p_k) @ D.T + w * (f - foot)

    t = (crop(p_a, u_a) - crop(p_b, u_b)).mean(axis=0)  # B's origin in A's frame
    R_a = _rot(yaw_a)

    def loop(translation: np.ndarray) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = R_a.T @ _rot(yaw_b)
        T[:3, 3] = R_a.T @ np.r_[translation, 0.0]
        return T

    # exact from the true displacement; from the measured one (all a loop has) to second order
    b_a, b_b = loop_distortion(loop(p_b - p_a), R_a, u_a, u_b)
    b = b_a + b_b
    assert t == pytest.approx(p_b - p_a + D @ b + w * (p_b - p_a - b), abs=1e-9)
    assert cal.loop_offset(p_b - p_a, b_a, b_b, (0.0, 0.0)) == pytest.approx(t - (p_b - p_a),
                                                                             abs=1e-9)
    measured = loop(t)
    b_meas = loop_distortion(measured, R_a, u_a, u_b)
    size = np.linalg.norm(D, 2) + abs(w)
    assert np.linalg.norm(sum(b_meas) - b) <= size * np.linalg.norm(p_b - p_a) + 1e-9
    back = corrected_loop(measured, R_a, b_meas, cal, (0.0, 0.0))[:3, 3]
    second_order = 2 * size**2 * np.linalg.norm(p_b - p_a) + 1e-9
    assert np.linalg.norm(back - R_a.T @ np.r_[p_b - p_a, 0.0]) <= second_order


def test_true_translation_undoes_the_dvls_scale_and_turn():
    cal = Calibration(scale=0.02, misalignment_rad=0.03, knots_m=(0.0, 1000.0, 2000.0),
                      drift=(0.01, -0.004))
    t = np.array([40.0, -3.0, 1.5])
    for distance, scale in ((0.0, 0.02), (500.0, 0.025), (1500.0, 0.023), (2500.0, 0.016)):
        assert cal.scale_at(distance) == pytest.approx(scale)
        measured = (1 + scale) * _rot(cal.misalignment_rad) @ t
        measured[2] = t[2]  # the depth sensor measures z
        assert cal.true_translation(measured, distance) == pytest.approx(t, abs=1e-12)


def test_the_drift_prior_is_a_random_walk_from_the_first_knot():
    prior = CalibrationPrior(scale=0.01, misalignment_rad=0.02, knots_m=(0.0, 1000.0, 3000.0))
    walk = 1e-4  # per sqrt metre
    free, info = prior.information(walk)
    assert list(free) == [0, 1, 3, 4]
    cal = Calibration(scale=0.004, misalignment_rad=0.01, knots_m=prior.knots_m,
                      drift=(0.002, -0.001))
    want = 0.5 * ((0.004 / 0.01) ** 2 + (0.01 / 0.02) ** 2 + 0.002**2 / (walk**2 * 1000)
                  + 0.003**2 / (walk**2 * 2000))
    assert prior.penalty(cal, walk) == pytest.approx(want)
    assert list(prior.information(0.0)[0]) == [0, 1]


def test_track_directions_follow_the_track_and_fall_back_to_the_heading():
    n = 40
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = _rot(0.3)
    poses[:20, :2, 3] = np.outer(np.arange(20), [0.0, 2.0])  # moving north, heading 0.3 rad
    poses[20:, :2, 3] = poses[19, :2, 3]  # then standing still
    u = track_directions(poses, np.array([10, 35]))
    assert u[0] == pytest.approx([0.0, 1.0])
    assert u[1] == pytest.approx([np.cos(0.3), np.sin(0.3)])


def _linear_graph(seed: int = 0, n: int = 30):
    """A linear problem in gtsam: doubles v_k measured as m_k + s t_k + m u_k + w q_k (the
    calibration's terms with known levers) and tied by steps; its builder, start, and the
    dense rows of the same least squares (the calibration in prior sigmas)."""
    import gtsam
    from gtsam.symbol_shorthand import V

    rng = np.random.default_rng(seed)
    prior = CalibrationPrior(scale=0.01, misalignment_rad=0.02, swath_scale=0.005)
    levers = rng.normal(0, 50.0, (n, 3))
    truth = np.array([0.013, -0.011, 0.004])
    v = np.cumsum(rng.normal(0, 0.3, n))
    m = v - levers @ truth + rng.normal(0, 0.05, n)
    s_meas, s_step = 0.05, 0.3

    def build(cal: Calibration):
        c = np.array([cal.scale, cal.misalignment_rad, cal.swath_scale])
        graph = gtsam.NonlinearFactorGraph()
        for k in range(n):
            graph.add(gtsam.PriorFactorDouble(V(k), float(m[k] + levers[k] @ c),
                                              gtsam.noiseModel.Isotropic.Sigma(1, s_meas)))
        for k in range(1, n):
            graph.add(gtsam.BetweenFactorDouble(V(k - 1), V(k), 0.0,
                                                gtsam.noiseModel.Isotropic.Sigma(1, s_step)))
        return graph

    start = gtsam.Values()
    for k in range(n):
        start.insert(V(k), 0.0)
    sig = np.array([prior.scale, prior.misalignment_rad, prior.swath_scale])
    rows, rhs = [], []
    for k in range(n):  # (v_k - m_k - levers_k . c) / s_meas, c = sig * z
        row = np.zeros(n + 3)
        row[k], row[n:] = 1 / s_meas, -levers[k] * sig / s_meas
        rows.append(row)
        rhs.append(m[k] / s_meas)
    for k in range(1, n):
        row = np.zeros(n + 3)
        row[k], row[k - 1] = 1 / s_step, -1 / s_step
        rows.append(row)
        rhs.append(0.0)
    for c in range(3):
        row = np.zeros(n + 3)
        row[n + c] = 1.0
        rows.append(row)
        rhs.append(0.0)
    return build, start, prior, np.array(rows), np.array(rhs)


def _lm(graph, values):
    import gtsam

    return gtsam.LevenbergMarquardtOptimizer(graph, values,
                                             gtsam.LevenbergMarquardtParams()).optimize()


@pytest.mark.parametrize("seed", range(3))
def test_the_estimate_is_the_joint_least_squares(seed):
    from gtsam.symbol_shorthand import V

    build, start, prior, rows, rhs = _linear_graph(seed)
    fit, values = estimate(build, start, prior, _lm)
    cal = fit.calibration
    z = np.linalg.lstsq(rows, rhs, rcond=None)[0]
    n = len(z) - 3
    assert (cal.scale, cal.misalignment_rad, cal.swath_scale) == pytest.approx(
        tuple(z[n:] * np.array([prior.scale, prior.misalignment_rad, prior.swath_scale])), abs=1e-9)
    assert [values.atDouble(V(k)) for k in range(n)] == pytest.approx(list(z[:n]), abs=1e-7)
    # a term whose prior sigma is 0 is held
    held = estimate(build, start, CalibrationPrior(0.01, 0.0, 0.005), _lm)[0].calibration
    assert held.misalignment_rad == 0.0 and held.scale != 0.0


def test_sparse_system_is_the_dense_jacobian():
    build, start, prior, _, _ = _linear_graph()
    graph = build(Calibration(0.01, 0.0, 0.0))
    for values in (start, _lm(graph, start)):  # residuals, and (nearly) none at the solution
        linear = graph.linearize(values)
        A, b = sparse_system(linear)
        dense_A, dense_b = linear.jacobian()
        assert np.allclose(A.toarray(), dense_A) and np.allclose(b, dense_b)
    # exactly none: b's column is not in the triplets at all
    import gtsam
    from gtsam.symbol_shorthand import X

    exact = gtsam.NonlinearFactorGraph()
    exact.add(gtsam.PriorFactorPose3(X(0), gtsam.Pose3(), gtsam.noiseModel.Isotropic.Sigma(6, 0.1)))
    at = gtsam.Values()
    at.insert(X(0), gtsam.Pose3())
    A, b = sparse_system(exact.linearize(at))
    assert A.shape == (6, 6) and np.allclose(A.toarray(), 10 * np.eye(6)) and not b.any()

"""The pose graph: iSAM2 in survey order, robust loops, batch solvers, g2o export."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from bathyslam.config import GraphConfig
from bathyslam.geometry import euler_to_matrix, make_poses, se3_exp, se3_log
from bathyslam.absolute import Absolute
from bathyslam.graph import Edge, lone_loops, optimise, write_g2o
from bathyslam.evaluation.trajectory import ate


def _config(**fields) -> GraphConfig:
    """These graphs have no heading states (`tests/test_heading.py` has those): the
    odometry's relative yaw as iSAM2 has it, keyframe 0's heading held."""
    return GraphConfig(**{"heading_model": "none", **fields})


SIG = np.array([0.002, 0.002, 0.01, 0.05, 0.05, 0.02])  # odometry sigmas [rot, trans]


def square_laps(seed: int = 0, laps: int = 4, side: int = 10):
    """Poses around a 40 m square (10 per side), noisy odometry, and loops between laps."""
    rng = np.random.default_rng(seed)
    per_lap = 4 * side
    n = laps * per_lap + 1
    truth = []
    for k in range(n):
        s, pos = divmod(k % per_lap, side)
        yaw = np.pi / 2 * s
        corners = np.array([[0, 0], [40, 0], [40, 40], [0, 40]], float)
        start = corners[s]
        direction = np.array([np.cos(yaw), np.sin(yaw)])
        xy = start + direction * 4.0 * pos
        truth.append(make_poses(euler_to_matrix(0.0, 0.0, yaw), np.r_[xy, -20.0]))
    truth = np.array(truth)
    cov = np.diag(SIG**2)
    odometry, dr = [], [truth[0]]
    for k in range(1, n):
        T = np.linalg.solve(truth[k - 1], truth[k]) @ se3_exp(rng.normal(0, SIG))
        odometry.append(Edge(k - 1, k, T, cov))
        dr.append(dr[-1] @ T)
    loops = []
    loop_cov = np.diag(np.r_[[0.002] * 3, [0.05] * 3] ** 2)
    for k in range(per_lap, n, 3):
        i = k - per_lap
        T = np.linalg.solve(truth[i], truth[k]) @ se3_exp(rng.normal(0, np.sqrt(np.diag(loop_cov))))
        loops.append(Edge(i, k, T, loop_cov))
    return truth, np.array(dr), odometry, loops


def test_loops_correct_the_drift():
    truth, dr, odometry, loops = square_laps()
    res = optimise(dr, odometry, loops, _config())
    a_dr, a_opt = ate(dr, truth)["ate_rmse_m"], ate(res.poses, truth)["ate_rmse_m"]
    assert a_opt < 0.3 * a_dr
    assert res.final_error < res.initial_error
    assert np.median(res.loop_weights) > 0.5
    # iSAM2's online estimate already holds the loops; LM only polishes it
    assert ate(res.online_poses, truth)["ate_rmse_m"] < 1.5 * a_opt


def _tilt_deg(poses: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Angle between the estimated and the true body-frame up."""
    up = np.einsum("kji,j->ki", poses[:, :3, :3], [0.0, 0.0, 1.0])
    up_true = np.einsum("kji,j->ki", truth[:, :3, :3], [0.0, 0.0, 1.0])
    return np.degrees(np.arccos(np.clip((up * up_true).sum(axis=1), -1.0, 1.0)))


@pytest.mark.parametrize("batch", ["lm", "gnc"])
def test_tilt_and_depth_factors_hold_what_is_measured_absolutely(batch):
    """Loops that all claim a little climb and pitch (a registration bias) walk the depth
    and tilt of a graph of relative factors off, lap after lap; the keyframes' depth (by
    default) and tilt factors at the DR's measured values hold them, and leave the heading
    free (the DR's heading drift is still corrected)."""
    truth = square_laps()[0]
    rng = np.random.default_rng(3)
    n = len(truth)
    # DR: the track turns about the start (heading drift); tilt and depth are measured
    drift = np.stack([make_poses(euler_to_matrix(0.0, 0.0, 0.0015 * k),
                                 np.zeros(3)) for k in range(n)])
    noise = [make_poses(euler_to_matrix(*rng.normal(0, 0.002, 2), 0.0),
                        np.r_[0.0, 0.0, rng.normal(0, 0.02)]) for _ in range(n)]
    dr = drift @ truth @ np.stack(noise)
    cov = np.diag(SIG**2)
    odometry = [Edge(k - 1, k, np.linalg.solve(dr[k - 1], dr[k]), cov) for k in range(1, n)]
    loop_cov = np.diag(np.r_[[0.002] * 3, [0.05] * 3] ** 2)
    bias = se3_exp(np.r_[0.0, 0.003, 0.0, 0.0, 0.0, 0.15])  # within the loops' sigma x 3
    loops = [Edge(k - 40, k, np.linalg.solve(truth[k - 40], truth[k]) @ bias, loop_cov)
             for k in range(40, n, 3)]
    relative = optimise(dr, odometry, loops, _config(batch=batch)).poses
    held = optimise(dr, odometry, loops, _config(batch=batch, tilt_factor=True),
                    absolute=Absolute(tilt_rad=0.002, depth_m=0.05)).poses
    assert np.abs(relative[:, 2, 3] - truth[:, 2, 3]).max() > 0.5
    assert np.abs(held[:, 2, 3] - truth[:, 2, 3]).max() < 0.15
    measured = _tilt_deg(dr, truth).mean()  # the DR's own tilt error, 0.15 deg
    assert _tilt_deg(relative, truth).mean() > 2.5 * measured
    assert _tilt_deg(held, truth).mean() < 1.2 * measured
    assert ate(held, truth)["ate_rmse_m"] < 0.3 * ate(dr, truth)["ate_rmse_m"]
    # the default: depth held, tilt left to the loops and the odometry
    depth_only = optimise(dr, odometry, loops, _config(batch=batch),
                          absolute=Absolute(tilt_rad=0.002, depth_m=0.05)).poses
    assert np.abs(depth_only[:, 2, 3] - truth[:, 2, 3]).max() < 0.15
    # switched off in the config, the factors are not there
    off = optimise(dr, odometry, loops, _config(batch=batch, tilt_factor=False, depth_factor=False),
                   absolute=Absolute(tilt_rad=0.002, depth_m=0.05)).poses
    assert np.abs(off - relative).max() < 1e-6


@pytest.mark.parametrize("batch", ["lm", "gnc", "none"])
def test_a_false_loop_is_down_weighted(batch):
    truth, dr, odometry, loops = square_laps()
    clean = optimise(dr, odometry, loops, _config(batch=batch)).poses
    bad = Edge(5, 100, np.linalg.solve(truth[5], truth[100]) @ se3_exp(np.r_[0, 0, 0.3, 8, -6, 0]),
               loops[0].covariance)
    res = optimise(dr, odometry, loops + [bad], _config(batch=batch))
    assert ate(res.poses, truth)["ate_rmse_m"] < 1.1 * ate(clean, truth)["ate_rmse_m"] + 0.02
    if batch == "gnc":
        return  # GNC weighs Gaussian loops itself; there is no kernel to switch off
    assert res.loop_weights[-1] < 0.05
    plain = optimise(dr, odometry, loops + [bad], _config(robust_kernel="none", batch=batch))
    assert ate(plain.poses, truth)["ate_rmse_m"] > 2 * ate(res.poses, truth)["ate_rmse_m"]


@pytest.mark.parametrize("seed", range(5))
def test_lone_loops_match_brute_force(seed):
    """Against a loop over every pair, repeated until nothing changes."""
    rng = np.random.default_rng(seed)
    eye = np.eye(4)
    loops = [Edge(int(i), int(i) + int(g), eye, np.eye(6))
             for i, g in zip(rng.integers(0, 40, 60), rng.integers(10, 30, 60))]
    kept = rng.random(60) < 0.8
    lone = np.zeros(60, dtype=bool)
    while True:
        live = [n for n in range(60) if kept[n] and not lone[n]]
        alone = [n for n in live if not any(
            m != n and abs(loops[m].i - loops[n].i) <= 2 and abs(loops[m].j - loops[n].j) <= 2
            for m in live)]
        if not alone:
            break
        lone[alone] = True
    assert np.array_equal(lone_loops(loops, kept, 2), lone) and lone.any() and (kept & ~lone).any()
    assert not lone_loops(loops, kept, 0).any()


def test_a_loop_no_neighbouring_loop_confirms_is_dropped():
    """The square's loops come every third keyframe: lone within 2 keyframes, confirmed
    within 3; a dropped loop leaves the kept ones' solution to the others."""
    truth, dr, odometry, loops = square_laps()
    near = optimise(dr, odometry, loops, _config(), support_keyframes=3)
    assert not near.lone.any() and near.kept.all()
    far = optimise(dr, odometry, loops, _config(), support_keyframes=2)
    assert far.lone.all() and not far.kept.any()
    assert ate(far.poses, truth)["ate_rmse_m"] > 2 * ate(near.poses, truth)["ate_rmse_m"]
    keep = optimise(dr, odometry, loops, _config(lone_loops="keep"), support_keyframes=2)
    assert not keep.lone.any() and keep.kept.all()


def test_huber_kernel_also_runs():
    truth, dr, odometry, loops = square_laps()
    res = optimise(dr, odometry, loops, _config(robust_kernel="huber", kernel_width=1.345))
    assert ate(res.poses, truth)["ate_rmse_m"] < 0.3 * ate(dr, truth)["ate_rmse_m"]


def test_g2o_round_trip(tmp_path):
    truth, dr, odometry, loops = square_laps()
    res = optimise(dr, odometry, loops, _config())
    path = write_g2o(tmp_path / "graph.g2o", odometry, loops, res.poses)
    graph, values = gtsam.readG2o(str(path), True)
    assert graph.size() == len(odometry) + len(loops)
    assert values.size() == len(dr)
    got = np.array([values.atPose3(k).matrix() for k in range(len(dr))])
    assert np.abs(got[:, :3, 3] - res.poses[:, :3, 3]).max() < 1e-4


def test_se3_exp_log_match_gtsam():
    rng = np.random.default_rng(1)
    xi = rng.normal(size=(40, 6))
    xi[:4, :3] *= 1e-7  # the small-angle branch
    T = se3_exp(xi)
    ref = np.array([gtsam.Pose3.Expmap(x).matrix() for x in xi])
    assert np.abs(T - ref).max() < 1e-12
    logs = np.array([gtsam.Pose3.Logmap(gtsam.Pose3(r)) for r in ref])
    assert np.abs(se3_log(T) - logs).max() < 1e-9


def test_an_ill_posed_graph_is_a_clear_error():
    from bathyslam.errors import BathyslamError

    truth, dr, odometry, loops = square_laps()
    broken = [Edge(e.i, e.j, e.T, np.zeros((6, 6)) + np.diag([1e-300] * 6)) for e in odometry]
    with pytest.raises(BathyslamError, match="pose graph"):
        optimise(dr, broken, [], _config())


def _miscalibrated(scale: float = 0.02, misalignment: float = 0.0):
    """Square laps whose odometry translations are all `scale` long and turned by
    `misalignment` (a DVL's calibration, prior sigmas 3 % and 0.05 rad, carried on each edge
    as iSAM2 has it), loops 3 steps past a lap at the true relative poses plus the crops'
    distortion by that calibration (`calibration.loop_distortion`), and the batch model."""
    from bathyslam.calibration import Calibration, CalibrationPrior, loop_distortion
    from bathyslam.batch import BatchModel

    truth, _, _, _ = square_laps()
    sigma = np.array([0.03, 0.05])
    c, s = np.cos(misalignment), np.sin(misalignment)
    M = (1 + scale) * np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1 / (1 + scale)]])
    free = np.diag(SIG**2)
    dr, odometry = [truth[0]], []
    for k in range(1, len(truth)):
        T = np.linalg.solve(truth[k - 1], truth[k])
        T[:3, 3] = M @ T[:3, 3]
        d = T[:3, :3].T @ T[:3, 3]  # the step in frame k, where the covariance is
        cov = free.copy()
        cov[3:, 3:] += sigma[0] ** 2 * np.outer(d, d)
        odometry.append(Edge(k - 1, k, T, cov))
        dr.append(dr[-1] @ T)
    dr = np.array(dr)
    u = dr[:, :2, 0]  # the laps run straight ahead: the track's direction is the heading
    distance = 4.0 * np.arange(len(dr))
    cal = Calibration(scale, misalignment)
    loop_cov = np.diag(np.r_[[0.002] * 3, [0.05] * 3] ** 2)
    loops = []
    for i in range(0, len(truth) - 43, 2):
        T = np.linalg.solve(truth[i], truth[i + 43])
        b = loop_distortion(T, dr[i, :3, :3], u[i], u[i + 43])
        t = (dr[i, :3, :3] @ T[:3, 3])[:2]
        T[:3, 3] += dr[i, :3, :3].T @ np.r_[cal.loop_offset(t, *b, (distance[i], distance[i + 43])),
                                            0.0]
        loops.append(Edge(i, i + 43, T, loop_cov))
    batch = BatchModel(covariances=(free,) * len(odometry), directions=u, distances_m=distance,
                       calibration=CalibrationPrior(scale=sigma[0], misalignment_rad=sigma[1]),
                       heading=None, track=None)
    return truth, dr, odometry, loops, batch


def test_the_dvls_calibration_is_estimated():
    """Odometry 2 % long and turned by 0.02 rad (a DVL's scale error and misalignment), loops
    from crops distorted by it: as independent noise on each edge (iSAM2's model) the graph
    bends the laps to fit the loops; as the survey's calibration (`BatchModel`) the batch
    solve finds both and the laps, the profile's minimum that of a brute-force search."""
    truth, dr, odometry, loops, batch = _miscalibrated(0.02, 0.02)
    each = optimise(dr, odometry, loops, _config())
    one = optimise(dr, odometry, loops, _config(), batch=batch)
    assert each.calibration is None
    found = one.calibration.calibration
    assert found.scale == pytest.approx(0.02, abs=0.002)
    assert found.misalignment_rad == pytest.approx(0.02, abs=0.002)
    a_each, a_one = ate(each.poses, truth)["ate_rmse_m"], ate(one.poses, truth)["ate_rmse_m"]
    assert a_one < 0.3 * a_each
    off = optimise(dr, odometry, loops, _config(calibration=False), batch=batch)
    assert off.calibration is None

    # brute force: the graph's least error at each calibration, minimised over both directly
    from scipy.optimize import minimize

    from bathyslam.calibration import Calibration, corrected_loop, loop_distortion
    from bathyslam.batch import BatchModel

    fixed = BatchModel(covariances=batch.covariances, directions=batch.directions,
                       distances_m=batch.distances_m, calibration=None, heading=None, track=None)
    d = batch.distances_m

    def least(x: np.ndarray) -> float:
        cal = Calibration(*x)
        odo = [Edge(e.i, e.j, np.block([[e.T[:3, :3], cal.true_translation(
            e.T[:3, 3], 0.5 * (d[e.i] + d[e.j]))[:, None]], [np.zeros((1, 3)), np.ones((1, 1))]]),
            e.covariance) for e in odometry]
        lps = [Edge(e.i, e.j, corrected_loop(e.T, dr[e.i, :3, :3], loop_distortion(
            e.T, dr[e.i, :3, :3], batch.directions[e.i], batch.directions[e.j]), cal,
            (d[e.i], d[e.j])), e.covariance) for e in loops]
        return (optimise(dr, odo, lps, _config(), batch=fixed).final_error
                + batch.calibration.penalty(cal))

    best = minimize(least, [0.02, 0.02], method="Nelder-Mead",
                    options={"xatol": 1e-6, "fatol": 1e-9}).x
    assert found.scale == pytest.approx(best[0], abs=2e-4)
    assert found.misalignment_rad == pytest.approx(best[1], abs=2e-4)


def test_g2o_holds_the_graph_as_solved(tmp_path):
    """With the DVL's calibration, graph.g2o has the odometry as the batch solve took it (and
    the loops without the crops' distortion): read back and solved again (a prior on
    keyframe 0), its poses hardly move; the odometry as measured would pull them 2 % apart."""
    from bathyslam.graph import PoseGraph

    _, dr, odometry, loops, batch = _miscalibrated()
    graph = PoseGraph.from_config(_config(), support_keyframes=0, batch=batch)
    for k in range(len(dr)):
        graph.add_keyframe(dr[k], odometry[k - 1] if k else None)
        for e in loops:
            if e.j == k:
                graph.add_loop(e)
        graph.update()
    res = graph.solve()

    def moved(path) -> float:
        factors, values = gtsam.readG2o(str(path), True)
        factors.add(gtsam.PriorFactorPose3(0, values.atPose3(0),
                                           gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)))
        out = gtsam.LevenbergMarquardtOptimizer(factors, values,
                                                gtsam.LevenbergMarquardtParams()).optimize()
        return max(np.linalg.norm(out.atPose3(k).translation() - res.poses[k, :3, 3])
                   for k in range(len(dr)))

    solved = moved(graph.write_g2o(tmp_path / "solved.g2o", res))
    kept = [e for e, k in zip(loops, res.kept) if k]
    measured = moved(write_g2o(tmp_path / "measured.g2o", odometry, kept, res.poses))
    assert solved < 0.005  # 1e-5 m
    assert measured > 0.2  # 0.58 m

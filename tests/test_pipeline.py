"""The stages together on a small deep survey whose dead reckoning jumps at every turn:
the SLAM core's loops (revisits beyond the crop in DR included) and records, graph, map,
robustness to false loop factors, and the same results on every executor."""

from __future__ import annotations

import csv
import logging
import time
import warnings
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pytest

from bathyslam.compute import SerialExecutor, executor
from bathyslam.config import ComputeConfig, config_from_dict
from bathyslam.core import SlamResult
from bathyslam.evaluation.evaluator import RunEvaluator
from bathyslam.evaluation.robustness import false_loops
from bathyslam.evaluation.trajectory import ate
from bathyslam.graph import optimise
from bathyslam.io.native import write_survey
from bathyslam.loop_table import write_loops_csv
from bathyslam.pcss.detector import detect
from bathyslam.pcss.features import FeatureMaps
from bathyslam.pipeline import Mapped, Prepared, Run
from bathyslam.sim.simulate import simulate

SMALL = {"seed": 7, "simulation": {"preset": "deep", "sensors": {"quality": "poor"},
                                   "trajectory": {"n_lines": 3, "line_length_m": 500.0,
                                                  "cross_line_headings_deg": [90.0]},
                                   "terrain": {"margin_m": 150.0}},
         "submaps": {"keyframe_spacing_m": 25.0, "crop_half_size_m": 100.0, "n_points": 2048,
                     "half_window_pings": 100,
                     "min_points": 512},
         "pcss": {"neighbours": 30, "exclude_recent_pings": 300},
         "compute": {"executor": "serial"}}
TURN_JUMP_M = 100.0  # DR error added per 180 degrees of turn


def drifted_survey(folder: Path, jump_m: float = TURN_JUMP_M) -> Path:
    """SMALL's survey with its navigation replaced by the truth plus an error that jumps by
    TURN_JUMP_M at every 180 degrees of turn (bottom lock lost in the turns), at 30 degrees:
    the lines are +0, +100, +200 m off and the cross line +250 m, while each crop stays
    undistorted. The cross line's revisits of the first line are further off in DR than
    the crops are wide."""
    cfg = config_from_dict(SMALL)
    sim = simulate(cfg.simulation, cfg.seed)
    survey, T = sim.survey, sim.truth.poses
    yaw = np.unwrap(np.arctan2(T[:, 1, 0], T[:, 0, 0]))
    turns = np.r_[0.0, np.cumsum(np.abs(np.diff(yaw)))] / np.pi
    nav = T.copy()
    nav[:, :2, 3] += jump_m * turns[:, None] * [np.cos(np.pi / 6), np.sin(np.pi / 6)]
    return write_survey(replace(survey, imu=None, dvl=None, depth=None, provided_poses=nav),
                        folder / "survey.npz", sim.truth)


def drifted_config(path: Path):
    c = {k: v for k, v in SMALL.items() if k != "simulation"}
    return config_from_dict({**c, "dataset": {"format": "bathyslam", "path": str(path)},
                             "navigation": {"provided_sigma_frac": 0.1}})  # honest about the jumps


@dataclass(frozen=True)
class Done:
    """A finished small run: its Run, what the core was fed, found, and the map."""

    run: Run
    prep: Prepared
    result: SlamResult
    mapped: Mapped


def _run(config, folder, compute=None) -> Done:
    r = Run(config, folder)
    prep = r.prepare()
    with executor(compute or config.compute) as pool:
        result = r.slam(prep, pool)
        poses = r.corrected(prep, result)
        r.evaluation(prep, result, pool, poses)
        mapped = r.mapping(prep, poses)
    return Done(r, prep, result, mapped)


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    survey = drifted_survey(tmp_path_factory.mktemp("survey"))
    return _run(drifted_config(survey), tmp_path_factory.mktemp("run"))


def test_loops_fix_the_trajectory_and_the_map(small_run):
    r, ev = small_run.run, small_run.run.evaluated
    assert r.log.stats("verification").accepted >= 40
    assert ev.loops.verified.error_over_0p1d == 0
    assert ev.optimised.ate_rmse_m <= 0.1 * ev.dr.ate_rmse_m
    # the jumps are no DVL error: a calibration fitted to them (an 18 % scale, 31 m ATE)
    # lies far outside its prior and is disowned
    assert r.log.stats("graph").calibration.disowned
    mp = r.log.stats("mapping")
    assert mp.after.mean_m <= 0.5 * mp.before.mean_m


def test_the_recording_is_made_while_the_map_files_are_written(small_run):
    """`alongside` gets the map as soon as its grids exist, before the files are waited
    for; the stage's seconds leave out the time it ran, and its products are all listed."""
    r, prep, poses = small_run.run, small_run.prep, small_run.mapped.poses
    got = []

    def alongside(mapped: Mapped) -> None:
        time.sleep(1.5)
        got.append(mapped)

    start = time.perf_counter()
    mapped = r.mapping(prep, poses, alongside=alongside)
    took = time.perf_counter() - start
    entry = r.log.stages["mapping"]
    assert len(got) == 1 and got[0] is mapped
    assert np.array_equal(mapped.world, small_run.mapped.world)
    assert entry.seconds <= took - 1.4
    files = entry.stats.products["files"]
    assert set(files) == {"map_before.tif", "map_after.tif", "soundings_after.laz",
                          "navigation_after.csv"}
    assert all(r.folder.path(f).stat().st_size > 0 for f in files)


def test_the_graph_holds_each_keyframe_at_the_depth_its_sensor_measured(small_run):
    """The core hands the graph the DR's depth sigma; the solution keeps the measured depth
    (a graph of relative factors let loops walk it off)."""
    prep, res = small_run.prep, small_run.result
    assert res.absolute.depth_m == prep.dr.absolute_sigmas[1]  # provided poses: 0.5 m
    assert res.absolute.tilt_rad is None  # graph.tilt_factor is off by default
    off = res.graph.poses[:, 2, 3] - prep.dr.poses[prep.pings, 2, 3]
    assert np.abs(off).max() < 0.3  # measured 0.11 m; 1.31 m without the depth factor


def test_the_core_scores_only_crops_that_can_share_ground_in_its_estimate(small_run):
    """Without the place search, no pair is scored whose crops the estimate puts too far
    apart to overlap (2 sqrt(2) d for square crops), though the gates reach further."""
    loops, d = small_run.result.loops, small_run.run.d
    assert max(r.distance_m for r in loops) <= 2 * np.sqrt(2) * d
    assert max(r.gate_m for r in loops) > 2 * np.sqrt(2) * d


def test_the_online_search_closes_revisits_dead_reckoning_put_beyond_the_crop(small_run):
    """Revisits (truly < d/2 apart) that DR puts more than 2 d off, so their DR crops share
    no ground: the detector in the DR frame proposes few of them; the core, searching where
    the loops found so far have moved the estimate, closes nearly all, correctly."""
    prep, res, d = small_run.prep, small_run.result, small_run.run.d
    truth, P = small_run.run.evaluator.truth[prep.pings], prep.dr.poses[prep.pings]

    def far(i: int, q: int) -> bool:
        dr_error = np.linalg.solve(P[i], P[q]) - np.linalg.solve(truth[i], truth[q])
        return (np.linalg.norm(dr_error[:2, 3]) > 2 * d
                and np.linalg.norm(truth[i, :2, 3] - truth[q, :2, 3]) < 0.5 * d)

    dr = prep.dr
    in_dr = detect(prep.keyframes, res.features, small_run.run.config.resolved().pcss,
                   lambda ids, q: dr.relative_horizontal_sigma(prep.pings[ids], prep.pings[q]), d,
                   window_pings=small_run.run.config.submaps.half_window_pings)
    dr_far = [p for p in in_dr if far(p.match, p.query)]
    core_far = [r for r in res.loops if far(r.match, r.query)]
    closed = [r for r in core_far if r.verdict == "accepted"]
    truth_of = small_run.run.evaluator.loop_truth(closed)
    assert len(dr_far) >= 10 and sum(p.is_loop for p in dr_far) <= len(dr_far) // 3
    assert len(closed) >= 0.9 * len(dr_far)
    assert np.all(truth_of.pose_error_m < 0.1 * d)


def test_the_place_search_closes_revisits_pcss_cannot_see(tmp_path):
    """DR jumps 300 m at every turn (the sigma says so: 0.3 of the distance): revisits are
    1.5-6 crop widths off in DR, and even in the estimate the first ones are too far for
    PCSS's crops to share ground. The place search proposes them (Gamma below the threshold)
    from the seabed's shape alone, its shift seeds verification, and they close correctly."""
    survey = drifted_survey(tmp_path, jump_m=300.0)
    c = {k: v for k, v in SMALL.items() if k != "simulation"}
    config = config_from_dict({**c, "dataset": {"format": "bathyslam", "path": str(survey)},
                               "navigation": {"provided_sigma_frac": 0.3},
                               "pcss": {**SMALL["pcss"], "place_search": True}})
    done = _run(config, tmp_path / "run")
    prep, d, cfg = done.prep, done.run.d, done.run.config.pcss
    truth, P = done.run.evaluator.truth[prep.pings], prep.dr.poses[prep.pings]
    placed = [r for r in done.result.loops if r.place_score is not None]
    closed = [r for r in placed if r.verdict == "accepted"]
    assert len(closed) >= 2 and all(r.place_score > cfg.place_threshold for r in placed)
    for r in closed:
        assert r.similarity.gamma <= cfg.score_threshold  # PCSS did not see it
        dr_error = np.linalg.solve(P[r.match], P[r.query]) - np.linalg.solve(truth[r.match],
                                                                              truth[r.query])
        assert np.linalg.norm(dr_error[:2, 3]) > 4 * d  # two crop widths and more
    assert np.all(done.run.evaluator.loop_truth(closed).pose_error_m < 0.1 * d)
    ev = done.run.evaluated
    assert ev.loops.verified.error_over_0p1d == 0
    assert ev.optimised.ate_rmse_m < 0.1 * ev.dr.ate_rmse_m
    rows = list(csv.DictReader(open(write_loops_csv(tmp_path / "loops.csv", done.result.loops))))
    assert sum(row["place_score"] != "" for row in rows) == len(placed)


def test_the_place_search_finds_revisits_past_an_understated_gate(tmp_path, caplog):
    """The same jumps with a DR sigma a third as large (0.1 of the distance): the revisits lie
    past the detector's 3-sigma gate, so PCSS never scores them and nothing closes. The place
    search, looking out to 6 sigma, finds them and verification measures them right; the
    graph, whose odometry has the same understated sigma, refuses them, and the run says
    the navigation's sigma looks understated."""
    survey = drifted_survey(tmp_path, jump_m=300.0)
    c = {k: v for k, v in SMALL.items() if k != "simulation"}
    config = config_from_dict({**c, "dataset": {"format": "bathyslam", "path": str(survey)},
                               "navigation": {"provided_sigma_frac": 0.1},
                               "pcss": {**SMALL["pcss"], "place_search": True}})
    with caplog.at_level(logging.WARNING, logger="bathyslam.pipeline"):
        done = _run(config, tmp_path / "run")
    d, cfg = done.run.d, done.run.config.pcss
    past = [r for r in done.result.loops if r.past_gate]
    assert len(past) >= 2
    reach = np.sqrt(2) * d
    for r in past:
        detector_gate = reach + cfg.gate_sigmas / cfg.place_gate_sigmas * (r.gate_m - reach)
        assert detector_gate < r.distance_m <= r.gate_m and r.place_score > cfg.place_threshold
    measured = [r for r in past if r.is_factor]
    assert len(measured) >= 2
    assert np.all(done.run.evaluator.loop_truth(measured).pose_error_m < 0.1 * d)
    assert "past the navigation gate" in caplog.text
    rows = list(csv.DictReader(open(write_loops_csv(tmp_path / "loops.csv", done.result.loops))))
    assert sum(row["past_gate"] == "yes" for row in rows) == len(past)
    assert done.run.log.stats("detection").place_past_gate == len(past)


def test_records_carry_every_verdict_consistently(small_run):
    """One record per scored pair: verdicts agree with Gamma, verification and the graph."""
    res, thr = small_run.result, small_run.run.config.pcss.score_threshold
    assert len({(r.query, r.match) for r in res.loops}) == len(res.loops)
    for r in res.loops:
        assert (r.verdict == "no loop") == (r.similarity.gamma <= thr)
        assert (r.verification is not None) == (r.verdict in ("rejected", "accepted", "dropped"))
        assert r.distance_m <= r.gate_m and r.query_ping - r.match_ping >= 300
        if r.verification is not None:
            assert r.verification.accepted == r.is_factor
    assert sum(r.is_factor for r in res.loops) == len(res.loop_factors) == len(res.graph.kept)


def test_twenty_percent_false_loops_leave_the_ate_within_ten_percent(small_run):
    prep, res = small_run.prep, small_run.result
    truth, pings, d = small_run.run.evaluator.truth, prep.pings, small_run.run.d
    loops = res.kept_factors()
    cov = np.median([e.covariance for e in loops], axis=0)
    bad = false_loops(truth[pings, :2, 3], max(1, round(0.2 * len(loops))), d, cov,
                      np.random.default_rng(0))
    cfg = small_run.run.config.graph
    clean = optimise(prep.dr.poses[pings], list(res.odometry), loops, cfg, absolute=res.absolute)
    injected = optimise(prep.dr.poses[pings], list(res.odometry), [*loops, *bad], cfg,
                        absolute=res.absolute)
    assert np.all(injected.loop_weights[len(loops):] < 0.1)  # every false loop disowned
    assert ate(injected.poses, truth[pings])["ate_rmse_m"] <= 1.1 * ate(clean.poses,
                                                                        truth[pings])["ate_rmse_m"]


def test_the_protocol_sends_a_cluster_each_keyframes_maps_once():
    """The evaluator's balanced protocol on a cluster: the maps go to the shared data, not
    into every task graph (60 MB of them here: dask warns of graphs over 10 MB)."""
    distributed = pytest.importorskip("distributed")
    rng = np.random.default_rng(0)
    n, pts = 40, 20_000
    xy = np.column_stack([300.0 * (np.arange(n) % 20), np.zeros(n)])  # two passes over 20 places
    features = [FeatureMaps(points=np.column_stack([xy[k] + rng.uniform(-100, 100, (pts, 2)),
                                                    rng.normal(size=pts)]),
                            maps=rng.random((pts, 6))) for k in range(n)]
    pings = np.arange(n) * 2000
    truth = np.tile(np.eye(4), (pings[-1] + 1, 1, 1))
    truth[pings, :2, 3] = xy
    cfg = config_from_dict({"submaps": {"keyframe_spacing_m": 50.0, "crop_half_size_m": 100.0}})
    evaluator = RunEvaluator(cfg, truth, pings)
    positions = np.column_stack([xy, np.zeros(n)])
    expect, _ = evaluator.protocol(features, positions, SerialExecutor())
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None, host="127.0.0.1") as cluster:
        with executor(ComputeConfig(executor="dask", scheduler=cluster.scheduler_address)) as pool:
            with warnings.catch_warnings():
                warnings.filterwarnings("error", "Sending large graph")
                got, _ = evaluator.protocol(features, positions, pool)
    assert got == expect and expect[0].positives > 0


@pytest.mark.parametrize("kind", ["processes", "dask"])
def test_parallel_executors_give_exactly_the_serial_loops(small_run, kind, tmp_path):
    """Feature maps, exact scoring and verification on 2 processes, or on a Dask cluster
    the test starts, reproduce the serial run bit for bit, poses included; on the cluster
    each keyframe's maps and crop travel once (no task graph carries them: dask warns of
    graphs over 10 MB, and that warning fails the test)."""
    distributed = pytest.importorskip("distributed") if kind == "dask" else None
    if kind == "dask":
        cluster = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                           dashboard_address=None, host="127.0.0.1")
        cfg = ComputeConfig(executor="dask", scheduler=cluster.scheduler_address)
    else:
        cluster, cfg = None, ComputeConfig(executor="processes", workers=2)
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("error", "Sending large graph")
            done = _run(small_run.run.config, tmp_path, cfg)
    finally:
        if cluster is not None:
            cluster.close()
    a, b = done.result, small_run.result
    assert len(a.loops) == len(b.loops) > 0
    for x, y in zip(a.loops, b.loops):
        assert (x.query, x.match, x.verdict, x.reason) == (y.query, y.match, y.verdict, y.reason)
        assert np.array_equal(x.similarity.S, y.similarity.S)
        if x.verification is not None:
            assert np.array_equal(x.verification.T, y.verification.T)
            assert np.array_equal(x.verification.covariance, y.verification.covariance,
                                  equal_nan=True)
    assert np.array_equal(a.graph.poses, b.graph.poses)
    ev, ref = done.run.evaluated, small_run.run.evaluated
    assert ev.paper_protocol == ref.paper_protocol
    assert ev.position_free_protocol == ref.position_free_protocol

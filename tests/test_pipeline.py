"""The stages together on a small deep survey: verified loops, graph, map, and robustness
to false loop factors."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from bathyslam.compute import executor
from bathyslam.config import ComputeConfig, config_from_dict
from bathyslam.evaluation.robustness import false_loops
from bathyslam.pipeline import Run

SMALL = {"seed": 7, "simulation": {"preset": "deep", "sensors": {"quality": "poor"},
                                   "trajectory": {"n_lines": 3, "line_length_m": 500.0,
                                                  "cross_line_headings_deg": [90.0]},
                                   "terrain": {"margin_m": 150.0}},
         "submaps": {"keyframe_spacing_m": 25.0, "crop_half_size_m": 100.0, "n_points": 2048,
                     "half_window_pings": 100,
                     "min_points": 512},
         "pcss": {"neighbours": 30, "exclude_recent_pings": 300},
         "compute": {"executor": "serial"}}


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    r = Run(config_from_dict(SMALL), tmp_path_factory.mktemp("run"))
    r.survey()
    r.navigation()
    r.submaps()
    with executor(r.config.compute) as pool:
        r.detection(pool)
        r.verification(pool)
    r.graph()
    r.mapping()
    return r


def test_loops_fix_the_trajectory_and_the_map(small_run):
    r = small_run
    ver = r.log.stages["verification"]
    assert ver["accepted"] >= 5
    assert ver["accepted_error_over_0p1d"] == 0
    mp = r.log.stages["mapping"]
    assert mp["optimised"]["ate_rmse_m"] <= 0.5 * mp["dr"]["ate_rmse_m"]
    assert mp["after"]["consistency_mean_m"] <= 0.7 * mp["before"]["consistency_mean_m"]


def test_twenty_percent_false_loops_leave_the_ate_within_ten_percent(small_run):
    r = small_run
    clean = r.log.stages["mapping"]["optimised"]["ate_rmse_m"]
    cov = np.median([e.covariance for e in r.loops], axis=0)
    bad = false_loops(r.truth[r.pings, :2, 3], max(1, round(0.2 * len(r.loops))), r.d, cov,
                      np.random.default_rng(0))
    try:
        r.graph(extra_loops=bad)
        r.mapping()
        injected = r.log.stages["mapping"]["optimised"]["ate_rmse_m"]
        assert np.all(r.result.loop_weights[len(r.loops):] < 0.1)  # every false loop disowned
    finally:
        r.graph()
        r.mapping()
    assert injected <= 1.1 * clean


@pytest.mark.parametrize("kind", ["processes", "dask"])
def test_parallel_executors_give_exactly_the_serial_loops(small_run, kind, tmp_path):
    """Feature maps, exact scoring and verification on 2 processes, or on a Dask cluster
    the test starts, reproduce the serial run bit for bit."""
    distributed = pytest.importorskip("distributed") if kind == "dask" else None
    r = Run(small_run.config, tmp_path)
    r.survey()
    r.navigation()
    r.submaps()
    if kind == "dask":
        cluster = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                           dashboard_address=None, host="127.0.0.1")
        cfg = ComputeConfig(executor="dask", scheduler=cluster.scheduler_address)
    else:
        cluster, cfg = None, ComputeConfig(executor="processes", workers=2)
    try:
        with executor(cfg) as pool:
            r.detection(pool)
            r.verification(pool)
    finally:
        if cluster is not None:
            cluster.close()
    assert len(r.pairs) == len(small_run.pairs) > 0
    for a, b in zip(r.pairs, small_run.pairs):
        assert (a.query, a.match, a.is_loop) == (b.query, b.match, b.is_loop)
        assert np.array_equal(a.similarity.S, b.similarity.S)
    det, ref = r.log.stages["detection"], small_run.log.stages["detection"]
    assert det["paper_protocol"] == ref["paper_protocol"]
    assert det["position_free_protocol"] == ref["position_free_protocol"]
    assert r.verifications.keys() == small_run.verifications.keys()
    for n, v in r.verifications.items():
        w = small_run.verifications[n]
        assert (v.accepted, v.reason) == (w.accepted, w.reason)
        assert np.array_equal(v.T, w.T) and np.array_equal(v.covariance, w.covariance, equal_nan=True)


def test_refinement_verifies_in_the_optimised_frame_and_scores_only_new_pairs(small_run):
    """Moving both keyframes of a loop by one rigid motion changes nothing in the measured
    relative pose; a refinement round scores no pair twice and keeps the loops clean."""
    r = small_run
    n = next(k for k, v in r.verifications.items() if v.accepted)
    C = np.tile(np.eye(4), (len(r.keyframes), 1, 1))
    C[:, :3, :3] = Rotation.from_euler("z", 7.0, degrees=True).as_matrix()
    C[:, :3, 3] = [40.0, -25.0, 0.0]
    with executor(r.config.compute) as pool:
        moved = r._verify([r.pairs[n]], pool, C)[0]
        assert moved.accepted
        assert np.allclose(moved.T, r.verifications[n].T, atol=0.05)  # m; rotations far tighter
        before = len(r.pairs)
        r.config.graph.refine_rounds = 2
        r.refinement(pool)
    xy = np.array([kf.position[:2] for kf in r.keyframes])
    assert all(np.isclose(p.dr_distance_m, np.linalg.norm(xy[p.query] - xy[p.match])) for p in r.pairs)
    keys = [(p.query, p.match) for p in r.pairs]
    assert len(set(keys)) == len(keys) and len(r.labels) == len(r.pairs) >= before
    ref = r.log.stages["refinement"]
    assert ref["rounds"] and ref["rounds"][-1]["keyframe_ate_rmse_m"] <= 1.05 * ref["keyframe_ate_rmse_m_before"]
    assert r.log.stages["graph"]["accepted_error_over_0p1d"] == 0

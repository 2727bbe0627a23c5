"""The stages together on a small deep survey: verified loops, graph, map, and robustness
to false loop factors."""

from __future__ import annotations

import numpy as np
import pytest

from bathyslam.compute import executor
from bathyslam.config import config_from_dict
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

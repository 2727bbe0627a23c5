"""Dead reckoning: exact on noise-free data, consistent covariances, dropouts, provided mode."""

from __future__ import annotations

import numpy as np
import pytest

from bathyslam.config import NavigationConfig
from bathyslam.evaluation.drift import drift_metrics
from bathyslam.navigation import dead_reckon, integrate_dvl_gyro
from bathyslam.sim.simulate import simulate
from bathyslam.survey import DvlData, Survey
from conftest import tiny_config

# tiny white noise only: ahrs's Madgwick returns NaN on perfectly consistent data
NEAR_NOISE_FREE = {"gyro_noise_dps": 1e-4, "gyro_bias_dps": 0.0, "accel_noise_mps2": 1e-4,
                   "accel_bias_mps2": 0.0, "mag_noise_ut": 1e-3, "mag_bias_ut": 0.0,
                   "dvl_noise_mps": 1e-5, "dvl_scale_error": 0.0, "dvl_dropout_per_hour": 0.0,
                   "depth_noise_m": 0.0, "depth_bias_m": 0.0}


def _survey(seed=3, **sensors):
    cfg = tiny_config("deep", seed=seed, sensors=sensors)
    return cfg, simulate(cfg.simulation, cfg.seed).survey


def test_noise_free_sensors_reproduce_the_truth():
    cfg, s = _survey(**NEAR_NOISE_FREE)
    dr = dead_reckon(s, cfg.navigation)
    m = drift_metrics(dr.poses, s.true_poses, dr.distance_m)
    assert m["max_drift_pct"] < 0.1
    assert m["heading_error_max_deg"] < 0.5
    assert dr.mode == "filter"
    assert dr.poses.shape == (s.n_pings, 4, 4) and dr.covariances.shape == (s.n_pings, 6, 6)


@pytest.mark.parametrize("seed", [1, 2, 3, 4])
def test_covariance_is_consistent_with_the_actual_error(seed):
    cfg, s = _survey(seed=seed, quality="poor")
    dr = dead_reckon(s, cfg.navigation)
    err = dr.poses[:, :3, 3] - s.true_poses[:, :3, 3]
    nees = []
    for k in range(s.n_pings // 4, s.n_pings, 20):
        R = dr.poses[k, :3, :3]
        C = R @ dr.covariances[k, 3:, 3:] @ R.T
        nees.append(err[k] @ np.linalg.solve(C, err[k]))
    mean_nees = float(np.mean(nees))  # expectation 3 for a consistent 3-D position estimate
    assert 0.05 < mean_nees < 9.0, mean_nees


def test_covariances_are_symmetric_positive_definite_and_grow():
    cfg, s = _survey()
    dr = dead_reckon(s, cfg.navigation)
    C = dr.covariances
    assert np.allclose(C, np.swapaxes(C, 1, 2))
    assert np.all(np.linalg.eigvalsh(C) > 0)
    horizontal = C[:, 3, 3] + C[:, 4, 4]
    assert horizontal[-1] > 10 * horizontal[1]


def test_relative_covariance_grows_with_separation_and_is_not_constant():
    cfg, s = _survey()
    dr = dead_reckon(s, cfg.navigation)
    near = dr.relative_covariance(100, 110)
    far = dr.relative_covariance(100, 400)
    assert np.trace(far[3:, 3:]) > 5 * np.trace(near[3:, 3:])
    assert np.trace(far[:3, :3]) > np.trace(near[:3, :3])
    T, cov = dr.relative(100, 400)
    assert np.allclose(dr.poses[100] @ T, dr.poses[400])
    assert np.all(np.linalg.eigvalsh(cov) > 0)


def test_vectorised_gate_sigma_matches_the_full_covariance():
    cfg, s = _survey()
    dr = dead_reckon(s, cfg.navigation)
    i = np.array([0, 50, 200, 399])
    fast = dr.relative_horizontal_sigma(i, 400)
    full = [np.sqrt(np.trace(dr._world_covariance(int(k), 400)[3:5, 3:5])) for k in i]
    assert np.allclose(fast, full, rtol=1e-6)


def test_dvl_dropout_is_bridged_with_growing_uncertainty():
    cfg, s = _survey()
    dvl = s.dvl
    valid = dvl.valid.copy()
    t = dvl.t_s
    gap = (t > 200) & (t < 260)
    valid[gap] = False
    vel = dvl.velocity_mps.copy()
    vel[gap] = np.nan
    s2 = Survey(**{**vars(s), "dvl": DvlData(t_s=t, velocity_mps=vel, valid=valid)})
    full, cut = dead_reckon(s, cfg.navigation), dead_reckon(s2, cfg.navigation)
    assert np.all(np.isfinite(cut.poses))
    k0, k1 = np.searchsorted(s.ping_time_s, [200, 259])
    growth_cut = np.trace(cut.random_position_cov[k1]) - np.trace(cut.random_position_cov[k0])
    growth_full = np.trace(full.random_position_cov[k1]) - np.trace(full.random_position_cov[k0])
    assert growth_cut > 20 * growth_full
    extra = np.linalg.norm(cut.poses[k1, :3, 3] - full.poses[k1, :3, 3])
    assert extra < 5.0  # 120 m travelled blind: the held body velocity follows the turns


def test_filter_beats_plain_integration():
    cfg, s = _survey(quality="poor")
    dr = dead_reckon(s, cfg.navigation)
    ekf = drift_metrics(dr.poses, s.true_poses, dr.distance_m)
    plain = drift_metrics(integrate_dvl_gyro(s), s.true_poses, dr.distance_m)
    assert ekf["max_error_m"] < plain["max_error_m"]


def test_provided_mode_uses_the_poses_and_a_distance_model():
    _, s = _survey()
    provided = Survey(**{**vars(s), "imu": None, "dvl": None, "provided_poses": s.true_poses})
    cfg = NavigationConfig(provided_sigma_frac=0.02)
    dr = dead_reckon(provided, cfg)
    assert dr.mode == "provided"
    assert np.array_equal(dr.poses, s.true_poses)
    k = s.n_pings - 1
    sigma_h = np.sqrt(dr.relative_covariance(0, k)[3, 3] + dr.relative_covariance(0, k)[4, 4])
    assert sigma_h == pytest.approx(np.sqrt(2) * 0.02 * dr.distance_m[k], rel=0.2)
    with pytest.raises(Exception, match="nothing to dead-reckon"):
        dead_reckon(Survey(**{**vars(s), "imu": None, "dvl": None}), cfg)

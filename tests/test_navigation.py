"""Dead reckoning: exact on noise-free data, consistent covariances, dropouts, provided mode."""

from __future__ import annotations

import numpy as np
import pytest

from bathyslam.config import NavigationConfig
from bathyslam.evaluation.drift import drift_metrics
from bathyslam.geometry import make_poses
from bathyslam.navigation import (JUMP_FRAC, JUMP_WINDOW, dead_reckon, integrate_dvl_gyro,
                                  position_jumps)
from bathyslam.sim.simulate import simulate
from bathyslam.survey import DvlData, Survey
from conftest import tiny_config

# tiny white noise only: ahrs's Madgwick returns NaN on perfectly consistent data
NEAR_NOISE_FREE = {"gyro_noise_dps": 1e-4, "gyro_bias_dps": 0.0, "accel_noise_mps2": 1e-4,
                   "accel_bias_mps2": 0.0, "mag_noise_ut": 1e-3, "mag_bias_ut": 0.0,
                   "dvl_noise_mps": 1e-5, "dvl_scale_error": 0.0, "dvl_dropout_per_hour": 0.0,
                   "depth_noise_m": 0.0, "depth_bias_m": 0.0}


def _survey(seed=3, **sensors):
    """The config, the tiny deep survey with these sensor settings, and its true poses."""
    cfg = tiny_config("deep", seed=seed, sensors=sensors)
    sim = simulate(cfg.simulation, cfg.seed)
    return cfg, sim.survey, sim.truth.poses


def test_noise_free_sensors_reproduce_the_truth():
    cfg, s, T = _survey(**NEAR_NOISE_FREE)
    dr = dead_reckon(s, cfg.navigation)
    m = drift_metrics(dr.poses, T, dr.distance_m)
    assert m["max_drift_pct"] < 0.1
    assert m["heading_error_max_deg"] < 0.5
    assert dr.mode == "filter"
    assert dr.poses.shape == (s.n_pings, 4, 4) and dr.covariances.shape == (s.n_pings, 6, 6)


@pytest.mark.parametrize("seed", [1, 2, 3, 4])
def test_covariance_is_consistent_with_the_actual_error(seed):
    cfg, s, T = _survey(seed=seed, quality="poor")
    dr = dead_reckon(s, cfg.navigation)
    err = dr.poses[:, :3, 3] - T[:, :3, 3]
    nees = []
    for k in range(s.n_pings // 4, s.n_pings, 20):
        R = dr.poses[k, :3, :3]
        C = R @ dr.covariances[k, 3:, 3:] @ R.T
        nees.append(err[k] @ np.linalg.solve(C, err[k]))
    mean_nees = float(np.mean(nees))  # expectation 3 for a consistent 3-D position estimate
    assert 0.05 < mean_nees < 9.0, mean_nees


def test_covariances_are_symmetric_positive_definite_and_grow():
    cfg, s, T = _survey()
    dr = dead_reckon(s, cfg.navigation)
    C = dr.covariances
    assert np.allclose(C, np.swapaxes(C, 1, 2))
    assert np.all(np.linalg.eigvalsh(C) > 0)
    horizontal = C[:, 3, 3] + C[:, 4, 4]
    assert horizontal[-1] > 10 * horizontal[1]


def test_relative_covariance_grows_with_separation_and_is_not_constant():
    cfg, s, T = _survey()
    dr = dead_reckon(s, cfg.navigation)
    near = dr.relative_covariance(100, 110)
    far = dr.relative_covariance(100, 400)
    assert np.trace(far[3:, 3:]) > 5 * np.trace(near[3:, 3:])
    assert np.trace(far[:3, :3]) > np.trace(near[:3, :3])
    T, cov = dr.relative(100, 400)
    assert np.allclose(dr.poses[100] @ T, dr.poses[400])
    assert np.all(np.linalg.eigvalsh(cov) > 0)


def test_relative_covariance_without_the_scale_error_leaves_out_only_it():
    """What the batch solve carries as one variable is sigma_s^2 D D^T, D the horizontal
    displacement (world), rotated into the later pose's frame: nothing else changes."""
    cfg, s, T = _survey()
    dr = dead_reckon(s, cfg.navigation)
    D = dr.poses[400, :3, 3] - dr.poses[100, :3, 3]
    D[2] = 0.0
    D_body = dr.poses[400, :3, :3].T @ D
    gap = dr.relative_covariance(100, 400) - dr.relative_covariance(100, 400, scale=False)
    expected = np.zeros((6, 6))
    expected[3:, 3:] = cfg.navigation.dvl_scale_sigma**2 * np.outer(D_body, D_body)
    assert np.abs(expected).max() > 0.01
    assert np.allclose(gap, expected, atol=1e-12)


def test_vectorised_gate_sigma_matches_the_full_covariance():
    cfg, s, T = _survey()
    dr = dead_reckon(s, cfg.navigation)
    i = np.array([0, 50, 200, 399])
    fast = dr.relative_horizontal_sigma(i, 400)
    full = [np.sqrt(np.trace(dr._world_covariance(int(k), 400)[3:5, 3:5])) for k in i]
    assert np.allclose(fast, full, rtol=1e-6)


def test_dvl_dropout_is_bridged_with_growing_uncertainty():
    cfg, s, T = _survey()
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
    cfg, s, T = _survey(quality="poor")
    dr = dead_reckon(s, cfg.navigation)
    ekf = drift_metrics(dr.poses, T, dr.distance_m)
    plain = drift_metrics(integrate_dvl_gyro(s), T, dr.distance_m)
    assert ekf["max_error_m"] < plain["max_error_m"]


def test_depth_is_absolute_only_where_a_sensor_measures_it():
    cfg, s, T = _survey()
    nav = cfg.navigation
    assert dead_reckon(s, nav).absolute_sigmas[1] == pytest.approx(
        np.hypot(nav.depth_sigma_m, nav.depth_bias_sigma_m))
    assert dead_reckon(Survey(**{**vars(s), "depth": None}), nav).absolute_sigmas[1] is None
    provided = Survey(**{**vars(s), "imu": None, "dvl": None, "provided_poses": T})
    assert dead_reckon(provided, nav).absolute_sigmas[1] == nav.provided_sigma_z_m


def test_provided_mode_uses_the_poses_and_a_distance_model():
    _, s, T = _survey()
    provided = Survey(**{**vars(s), "imu": None, "dvl": None, "provided_poses": T})
    cfg = NavigationConfig(provided_sigma_frac=0.02)
    dr = dead_reckon(provided, cfg)
    assert dr.mode == "provided"
    assert np.array_equal(dr.poses, T)
    k = s.n_pings - 1
    sigma_h = np.sqrt(dr.relative_covariance(0, k)[3, 3] + dr.relative_covariance(0, k)[4, 4])
    assert sigma_h == pytest.approx(np.sqrt(2) * 0.02 * dr.distance_m[k], rel=0.2)
    with pytest.raises(Exception, match="nothing to dead-reckon"):
        dead_reckon(Survey(**{**vars(s), "imu": None, "dvl": None}), cfg)


def _track(n: int = 300, dt: float = 1.0, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Poses of a vehicle turning at 1 deg a ping with 2 cm position noise, and ping times."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * dt
    yaw = np.radians(np.arange(n) * 1.0)
    speed = 2.0 * (1 + 0.1 * np.sin(t / 30.0))
    xy = np.cumsum(np.column_stack([np.cos(yaw), np.sin(yaw)]) * (speed * dt)[:, None], axis=0)
    xy += rng.normal(0.0, 0.02, xy.shape)
    R = np.array([[[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]] for a in yaw])
    return make_poses(R, np.column_stack([xy, np.full(n, -50.0)])), t


def _slow_jumps(poses, t, jump_m):
    """position_jumps one step at a time (steps past either end repeat the end step)."""
    n = len(poses) - 1

    def velocity(m):
        m = min(max(m, 0), n - 1)
        return (poses[m + 1, :2, 3] - poses[m, :2, 3]) / (t[m + 1] - t[m])

    out = []
    for k in range(n):
        around = [velocity(m) for m in range(k - JUMP_WINDOW, k + JUMP_WINDOW + 1) if m != k]
        expected = np.median(around, axis=0) * (t[k + 1] - t[k])
        off = np.linalg.norm(poses[k + 1, :2, 3] - poses[k, :2, 3] - expected)
        if off > jump_m and off > JUMP_FRAC * np.linalg.norm(expected):
            out.append((k, off))
    return out


def test_position_jumps_finds_steps_off_the_local_motion_as_a_slow_loop_does():
    poses, t = _track()
    assert len(position_jumps(poses, t, 1.0)[0]) == 0  # turning, speed changing, noise: none
    for k, size in ((2, 3.0), (120, 9.0), (121, 4.0), (297, 1.5)):
        poses[k + 1:, 0, 3] += size  # the track jumps between ping k and k + 1
    jumps, sizes = position_jumps(poses, t, 1.0)
    assert jumps.tolist() == [2, 120, 121, 297]
    assert np.allclose(sizes, [3.0, 9.0, 4.0, 1.5], atol=0.15)
    slow = _slow_jumps(poses, t, 1.0)
    assert [k for k, _ in slow] == jumps.tolist()
    assert np.allclose([s for _, s in slow], sizes)
    assert len(position_jumps(poses, t, 0.0)[0]) == 0  # 0 turns it off


def test_sparse_pings_changing_speed_are_not_jumps():
    poses, t = _track(n=12, dt=9.0)  # a cut-out with pings seconds apart
    poses[6:, 0, 3] += 4.0  # 4 m against 18 m steps: a speed change, not a jump
    assert len(position_jumps(poses, t, 1.0)[0]) == 0


def test_a_jump_widens_every_relative_covariance_across_it():
    _, s, T = _survey()
    cfg = NavigationConfig(provided_sigma_frac=0.01)
    provided = Survey(**{**vars(s), "imu": None, "dvl": None, "provided_poses": T.copy()})
    smooth = dead_reckon(provided, cfg)
    provided.provided_poses[201:, :2, 3] += [6.0, 8.0]  # a 10 m fix between pings 200 and 201
    dr = dead_reckon(provided, cfg)
    assert dr.jumps.tolist() == [200] and dr.jump_sizes_m[0] == pytest.approx(10.0, abs=0.2)
    across = dr.relative_covariance(150, 250)[3:5, 3:5] - smooth.relative_covariance(150, 250)[3:5,
                                                                                               3:5]
    assert np.allclose(np.diag(across), dr.jump_sizes_m[0] ** 2, rtol=0.05)
    assert np.allclose(dr.relative_covariance(210, 250), smooth.relative_covariance(210, 250),
                       rtol=1e-3)  # both after it
    i = np.array([0, 150, 199, 201, 300])
    full = [np.sqrt(np.trace(dr._world_covariance(int(k), 400)[3:5, 3:5])) for k in i]
    assert np.allclose(dr.relative_horizontal_sigma(i, 400), full, rtol=1e-6)

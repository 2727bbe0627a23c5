"""The simulator: deterministic, exact ray casting, consistent sensors, varied seabed."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from bathyslam.geometry import matrix_to_euler, track_length, wrap_angle
from bathyslam.io.native import write_survey
from bathyslam.sim.simulate import simulate
from bathyslam.sim.trajectory import GRAVITY_MPS2
from conftest import tiny_config

NOISE_FREE = {"gyro_noise_dps": 0.0, "gyro_bias_dps": 0.0, "accel_noise_mps2": 0.0,
              "accel_bias_mps2": 0.0, "mag_noise_ut": 0.0, "mag_bias_ut": 0.0,
              "dvl_noise_mps": 0.0, "dvl_scale_error": 0.0, "dvl_dropout_per_hour": 0.0,
              "depth_noise_m": 0.0, "depth_bias_m": 0.0}


def test_same_seed_same_bytes_other_seed_other_survey(tmp_path):
    cfg = tiny_config("shallow")
    a = write_survey(simulate(cfg.simulation, 5).survey, tmp_path / "a")
    b = write_survey(simulate(cfg.simulation, 5).survey, tmp_path / "b")
    c = write_survey(simulate(cfg.simulation, 6).survey, tmp_path / "c")
    assert a.read_bytes() == b.read_bytes()
    assert a.read_bytes() != c.read_bytes()


@pytest.mark.parametrize("preset", ["deep", "shallow"])
def test_noise_free_soundings_lie_on_the_terrain(tiny_clean, preset):
    result = tiny_clean[preset]
    s = result.survey
    world = s.world_soundings(result.truth.poses)
    err = world[:, 2] - result.terrain.height(world[:, 0], world[:, 1])
    assert s.n_soundings > 1000
    assert np.abs(err).max() < 1e-3
    # every beam of every ping returned, fan across track in the vehicle frame
    assert s.n_soundings == s.n_pings * result.survey.meta["simulation"]["mbes"]["n_beams"]
    assert np.all(s.soundings[:, 2] < 0)
    assert np.abs(s.soundings[:, 0]).max() < 1e-9


def test_artefacts_move_soundings_off_the_terrain(tiny_deep):
    s = tiny_deep.survey
    world = s.world_soundings(tiny_deep.truth.poses)
    err = world[:, 2] - tiny_deep.terrain.height(world[:, 0], world[:, 1])
    assert np.abs(err).max() > 1.0  # spikes
    stats = s.meta["mbes_stats"]
    assert stats["dropouts"] > 0 and stats["outliers"] > 0


@pytest.fixture(scope="module")
def noise_free():
    cfg = tiny_config("deep", sensors=NOISE_FREE)
    return simulate(cfg.simulation, cfg.seed)


def test_gyro_integrates_to_true_attitude(noise_free):
    imu, motion = noise_free.survey.imu, noise_free.motion
    R = Rotation.from_matrix(motion.rotation(imu.t_s[:1]))
    dt = np.diff(imu.t_s)
    w_mid = 0.5 * (imu.gyro_rps[1:] + imu.gyro_rps[:-1])
    steps = Rotation.from_rotvec(w_mid * dt[:, None])
    # compose sequentially in blocks of 1 for exactness (cheap: tiny survey)
    Rs = [R]
    for k in range(len(steps)):
        Rs.append(Rs[-1] * steps[k])
    est = Rotation.concatenate(Rs).as_matrix()
    truth = motion.rotation(imu.t_s)
    err = np.degrees(np.linalg.norm(
        Rotation.from_matrix(np.swapaxes(truth, 1, 2) @ est).as_rotvec(), axis=1))
    assert err.max() < 0.05


def test_accelerometer_and_dvl_integrate_to_true_motion(noise_free):
    s, motion = noise_free.survey, noise_free.motion
    imu = s.imu
    # accelerometer: world acceleration = R f + g, integrates to the true velocity
    a_world = np.einsum("nij,nj->ni", motion.rotation(imu.t_s), imu.accel_mps2)
    a_world[:, 2] -= GRAVITY_MPS2
    dt = np.diff(imu.t_s)[:, None]
    v = motion.velocity(imu.t_s[:1]) + np.vstack(
        [np.zeros(3), np.cumsum(0.5 * (a_world[1:] + a_world[:-1]) * dt, axis=0)])
    assert np.abs(v - motion.velocity(imu.t_s)).max() < 0.01
    # DVL: body velocity rotated by the true attitude integrates to the true track
    dvl = s.dvl
    assert dvl.valid.all()
    v_world = np.einsum("nij,nj->ni", motion.rotation(dvl.t_s), dvl.velocity_mps)
    dt = np.diff(dvl.t_s)[:, None]
    p = motion.position(dvl.t_s[:1]) + np.vstack(
        [np.zeros(3), np.cumsum(0.5 * (v_world[1:] + v_world[:-1]) * dt, axis=0)])
    truth = motion.position(dvl.t_s)
    length = track_length(truth)
    assert np.linalg.norm(p - truth, axis=1).max() < 1e-3 * length
    # depth sensor and magnetometer
    assert np.allclose(s.depth.z_m, motion.z(s.depth.t_s))
    assert np.allclose(np.linalg.norm(imu.mag_ut, axis=1), 50.0)


def test_the_truth_is_the_motion_at_the_pings(noise_free):
    s, motion = noise_free.survey, noise_free.motion
    assert np.allclose(noise_free.truth.poses, motion.poses(s.ping_time_s))
    R = noise_free.truth.poses[:, :3, :3]
    assert np.allclose(R @ np.swapaxes(R, 1, 2), np.eye(3), atol=1e-12)


def test_trajectory_has_lines_cross_lines_and_turns():
    cfg = tiny_config("deep", trajectory={"cross_line_headings_deg": [90.0, 45.0]})
    result = simulate(cfg.simulation, 1)
    _, _, yaw = matrix_to_euler(result.truth.poses[:, :3, :3])
    rate = np.abs(np.gradient(np.unwrap(yaw), result.survey.ping_time_s))
    straight = yaw[rate < 1e-3]
    course = np.degrees(wrap_angle(2 * straight)) / 2  # direction-free, in (-90, 90]
    for heading in (0.0, 90.0, 45.0):
        near = np.abs(wrap_angle(np.radians(2 * (course - heading)))) < np.radians(4)
        assert near.mean() > 0.05, heading
    assert (rate > 0.01).mean() > 0.05  # turns between the lines
    speed = np.linalg.norm(np.diff(result.truth.poses[:, :3, 3], axis=0), axis=1)
    assert speed.std() > 0.01  # speed varies


@pytest.mark.parametrize("preset", ["deep", "shallow"])
def test_seabed_differs_from_place_to_place(preset):
    cfg = tiny_config(preset)
    terrain = simulate(cfg.simulation, 2).terrain
    h = terrain.heights
    win = int((100.0 if preset == "deep" else 10.0) / terrain.resolution_m)
    rough = []
    for i in range(0, h.shape[0] - win, win):
        for j in range(0, h.shape[1] - win, win):
            patch = h[i:i + win, j:j + win]
            yy, xx = np.mgrid[:win, :win]
            A = np.c_[xx.ravel(), yy.ravel(), np.ones(win * win)]
            resid = patch.ravel() - A @ np.linalg.lstsq(A, patch.ravel(), rcond=None)[0]
            rough.append(resid.std())
    rough = np.array(rough)
    assert len(rough) >= 12
    assert np.percentile(rough, 90) > 2.0 * np.percentile(rough, 10)


def test_depth_ranges_match_the_presets(tiny_clean):
    deep = tiny_clean["deep"].terrain.heights
    shallow = tiny_clean["shallow"].terrain.heights
    assert -300 <= deep.min() and deep.max() <= -150
    assert -15 <= shallow.min() and shallow.max() <= -3


def test_auv_keeps_altitude_and_boat_stays_at_surface(tiny_clean):
    deep = tiny_clean["deep"]
    p = deep.truth.poses[:, :3, 3]
    altitude = p[:, 2] - deep.terrain.height(p[:, 0], p[:, 1])
    assert 30 < altitude.min() and altitude.max() < 90
    boat = tiny_clean["shallow"].truth.poses[:, 2, 3]
    assert np.abs(boat).max() < 0.5


def _family(preset: str, **terrain):
    """The seabed of a preset over a 600 m x 300 m survey area."""
    from bathyslam.config import SimulationConfig
    from bathyslam.sim.terrain import make_terrain

    cfg = SimulationConfig.model_validate({"preset": preset, "terrain": terrain})
    return make_terrain(cfg.terrain, (0.0, 600.0, 0.0, 300.0), np.random.default_rng(1))


def _detail(h: np.ndarray, res: float) -> np.ndarray:
    """Relief between 5 m and 25 m wavelengths: the scale of a crop's features."""
    from scipy import ndimage

    return ndimage.gaussian_filter(h, 5.0 / res) - ndimage.gaussian_filter(h, 25.0 / res)


def test_terrain_families_differ_in_character():
    deep, glacial, plain = (_family(p) for p in ("deep", "glacial", "plain"))
    # glacial: relief runs along the ice flow (30 deg): gradients across it dominate
    gy, gx = np.gradient(_detail(glacial.heights, glacial.resolution_m))
    t = np.radians(30.0)
    along, across = gx * np.cos(t) + gy * np.sin(t), -gx * np.sin(t) + gy * np.cos(t)
    assert np.mean(across**2) > 1.6 * np.mean(along**2)  # 2.1 here; the fractal bed: 1.0
    gy, gx = np.gradient(_detail(deep.heights, deep.resolution_m))
    assert 0.7 < np.mean(gx**2) / np.mean(gy**2) < 1.4  # the fractal bed has no direction
    # plain: a fraction of the deep bed's detail
    assert _detail(plain.heights, 1.0).std() < 0.25 * _detail(deep.heights, 1.0).std()


def _navigation_family(family: str, level: str = "strong", **sensors):
    cfg = tiny_config("deep", sensors={"family": family, "level": level, "dvl_noise_mps": 0.0,
                                       "dvl_dropout_per_hour": 0.0, **sensors})
    return cfg, simulate(cfg.simulation, cfg.seed)


def _dvl_against_truth(result) -> tuple[np.ndarray, np.ndarray]:
    """The DVL's speed over the true one and its direction less the true one's (rad), per
    sample, in the vehicle frame."""
    dvl, motion = result.survey.dvl, result.motion
    v_true = np.einsum("nji,nj->ni", motion.rotation(dvl.t_s), motion.velocity(dvl.t_s))
    v = dvl.velocity_mps
    ratio = np.linalg.norm(v[:, :2], axis=1) / np.linalg.norm(v_true[:, :2], axis=1)
    turn = wrap_angle(np.arctan2(v[:, 1], v[:, 0]) - np.arctan2(v_true[:, 1], v_true[:, 0]))
    return ratio, turn


def test_each_navigation_family_makes_its_own_error():
    """compass: the magnetometer, no INS; gyro: an INS whose heading error starts near its
    alignment sigma and walks; dvl_scale: 2 % long; dvl_drift: a scale that wanders;
    misalignment: the DVL's axes turned 2 deg; mild levels smaller than strong."""
    cfg, compass = _navigation_family("compass")
    assert compass.survey.attitude is None and cfg.simulation.sensors.mag_bias_ut == 0.8
    cfg, gyro = _navigation_family("gyro")
    att = gyro.survey.attitude
    true_yaw = matrix_to_euler(gyro.motion.rotation(att.t_s))[2]
    error = np.degrees(wrap_angle(att.rpy_rad[:, 2] - true_yaw))
    s = cfg.simulation.sensors
    hours = att.t_s[-1] / 3600
    assert abs(error[0]) < 4 * s.ins_heading_sigma_deg
    assert 0.05 * s.ins_heading_walk_deg_per_sqrt_h * np.sqrt(hours) < np.ptp(error) \
        < 6 * s.ins_heading_walk_deg_per_sqrt_h * np.sqrt(hours)
    ratio, turn = _dvl_against_truth(_navigation_family("dvl_scale")[1])
    assert np.median(ratio) == pytest.approx(1.02, abs=1e-4) and np.abs(turn).max() < 1e-6
    mild, _ = _dvl_against_truth(_navigation_family("dvl_scale", "mild")[1])
    assert np.median(mild) == pytest.approx(1.005, abs=1e-4)
    ratio, _ = _dvl_against_truth(_navigation_family("dvl_drift", dvl_scale_error=0.0)[1])
    assert np.ptp(ratio) > 0.001 and ratio[0] == pytest.approx(1.0, abs=1e-9)
    ratio, turn = _dvl_against_truth(_navigation_family("misalignment", dvl_scale_error=0.0)[1])
    assert np.degrees(np.median(turn)) == pytest.approx(-2.0, abs=1e-6)
    assert np.median(ratio) == pytest.approx(1.0, abs=1e-9)


def test_fixes_come_from_gnss_at_the_ends_and_usbl_with_outliers():
    cfg = tiny_config("deep", fixes={"gnss": True, "usbl_interval_s": 20.0,
                                     "usbl_outlier_prob": 0.2, "usbl_outlier_m": 50.0})
    result = simulate(cfg.simulation, cfg.seed)
    fixes, t = result.survey.fixes, result.survey.ping_time_s
    assert fixes.t_s[0] == t[0] and fixes.t_s[-1] == t[-1] and np.all(np.diff(fixes.t_s) >= 0)
    usbl = fixes.sigma_m == cfg.simulation.fixes.usbl_sigma_m
    assert usbl.sum() == len(np.arange(t[0] + 20.0, t[-1], 20.0))
    off = np.linalg.norm(fixes.xy_m - result.motion.position(fixes.t_s)[:, :2], axis=1)
    assert np.all(off[~usbl] < 5 * cfg.simulation.fixes.gnss_sigma_m)
    outliers = off[usbl] > 20.0
    assert 0.05 < outliers.mean() < 0.4
    assert simulate(tiny_config("deep").simulation, 3).survey.fixes is None

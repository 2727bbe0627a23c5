"""Navigation sensors derived from the true motion, each at its own rate with its own errors.

IMU: specific force (reads +g up when level at rest, the convention ahrs expects), angular
rate and magnetic field in the body frame, with constant biases (a hard-iron offset for the
magnetometer) and white noise. DVL: body-frame velocity with a scale error (constant, or
drifting as a random walk), axes that may be turned from the vehicle's, noise and
bottom-lock dropouts. Depth sensor: world z with a bias and noise. INS: its attitude
output, the heading error a random walk from a calibrated start. Fixes: surface GNSS at the
ends of the dive and USBL, with outliers.
"""

from __future__ import annotations

import numpy as np

from bathyslam.config import FixesConfig, SensorsConfig
from bathyslam.geometry import matrix_to_euler
from bathyslam.sim.trajectory import GRAVITY_MPS2, Motion
from bathyslam.survey import AttitudeData, DepthData, DvlData, FixData, ImuData


def magnetic_field_world(cfg: SensorsConfig) -> np.ndarray:
    """Earth field in ENU (uT): horizontal part points north, positive dip points down."""
    dip = np.radians(cfg.mag_dip_deg)
    return cfg.mag_field_ut * np.array([0.0, np.cos(dip), -np.sin(dip)])


def _times(t_end: float, rate_hz: float) -> np.ndarray:
    return np.arange(int(np.floor(t_end * rate_hz)) + 1) / rate_hz


def simulate_imu(cfg: SensorsConfig, motion: Motion, rng: np.random.Generator) -> ImuData:
    t = _times(motion.t_end_s, cfg.imu_rate_hz)
    Rt = np.swapaxes(motion.rotation(t), 1, 2)
    gravity = np.array([0.0, 0.0, -GRAVITY_MPS2])
    f_body = np.einsum("nij,nj->ni", Rt, motion.acceleration(t) - gravity)
    m_body = Rt @ magnetic_field_world(cfg)
    gyro_bias = np.radians(cfg.gyro_bias_dps) * rng.standard_normal(3)
    accel_bias = cfg.accel_bias_mps2 * rng.standard_normal(3)
    hard_iron = rng.standard_normal(3)
    hard_iron *= cfg.mag_bias_ut / np.linalg.norm(hard_iron)
    n = len(t)
    return ImuData(
        t_s=t,
        accel_mps2=f_body + accel_bias + cfg.accel_noise_mps2 * rng.standard_normal((n, 3)),
        gyro_rps=motion.body_rates(t) + gyro_bias
        + np.radians(cfg.gyro_noise_dps) * rng.standard_normal((n, 3)),
        mag_ut=m_body + hard_iron + cfg.mag_noise_ut * rng.standard_normal((n, 3)),
    )


def bottom_lock(t: np.ndarray, per_hour: float, mean_s: float,
                rng: np.random.Generator) -> np.ndarray:
    """True where the DVL has bottom lock: Poisson-timed losses of exponential duration."""
    valid = np.ones(len(t), dtype=bool)
    if per_hour <= 0 or len(t) == 0:
        return valid
    n_events = rng.poisson(per_hour * (t[-1] - t[0]) / 3600.0)
    starts = rng.uniform(t[0], t[-1], n_events)
    ends = starts + rng.exponential(mean_s, n_events)
    for s, e in zip(starts, ends):
        valid[(t >= s) & (t < e)] = False
    return valid


def random_walk(t: np.ndarray, per_sqrt_h: float, rng: np.random.Generator) -> np.ndarray:
    """A random walk from 0 at t[0] sampled at times t, growing by `per_sqrt_h` in an hour."""
    steps = per_sqrt_h * np.sqrt(np.diff(t) / 3600.0) * rng.standard_normal(len(t) - 1)
    return np.concatenate([[0.0], np.cumsum(steps)])


def simulate_dvl(cfg: SensorsConfig, motion: Motion, rng: np.random.Generator) -> DvlData:
    t = _times(motion.t_end_s, cfg.dvl_rate_hz)
    Rt = np.swapaxes(motion.rotation(t), 1, 2)
    v_body = np.einsum("nij,nj->ni", Rt, motion.velocity(t))
    scale = 1.0 + cfg.dvl_scale_offset + cfg.dvl_scale_error * rng.standard_normal()
    if cfg.dvl_misalignment_deg:  # the DVL's axes turned about the vehicle's z
        turn = np.radians(cfg.dvl_misalignment_deg)
        c, s = np.cos(turn), np.sin(turn)
        v_body = v_body @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    v_meas = scale * v_body + cfg.dvl_noise_mps * rng.standard_normal(v_body.shape)
    valid = bottom_lock(t, cfg.dvl_dropout_per_hour, cfg.dvl_dropout_mean_s, rng)
    if cfg.dvl_scale_walk_per_sqrt_h:
        v_meas *= (1.0 + random_walk(t, cfg.dvl_scale_walk_per_sqrt_h, rng))[:, None]
    v_meas[~valid] = np.nan
    return DvlData(t_s=t, velocity_mps=v_meas, valid=valid)


def simulate_ins(cfg: SensorsConfig, motion: Motion, rng: np.random.Generator) -> AttitudeData:
    """An INS's attitude: the true roll and pitch with white noise, the true heading plus an
    error that starts at N(0, ins_heading_sigma_deg) (its alignment) and walks."""
    t = _times(motion.t_end_s, cfg.ins_rate_hz)
    roll, pitch, yaw = matrix_to_euler(motion.rotation(t))
    start = np.radians(cfg.ins_heading_sigma_deg) * rng.standard_normal()
    heading_error = start + np.radians(random_walk(t, cfg.ins_heading_walk_deg_per_sqrt_h, rng))
    tilt = np.radians(cfg.ins_tilt_sigma_deg) * rng.standard_normal((2, len(t)))
    return AttitudeData(t_s=t, rpy_rad=np.column_stack([roll + tilt[0], pitch + tilt[1],
                                                        yaw + heading_error]))


def simulate_fixes(cfg: FixesConfig, motion: Motion, ping_time_s: np.ndarray,
                   rng: np.random.Generator) -> FixData | None:
    """Surface GNSS at the first and last ping and USBL every `usbl_interval_s`, each the true
    position plus N(0, sigma) per axis, a share of the USBL fixes far off (outliers, which
    keep their stated sigma); None when there are none."""
    t_gnss = ping_time_s[[0, -1]] if cfg.gnss else np.zeros(0)
    t_usbl = (np.arange(ping_time_s[0] + cfg.usbl_interval_s, ping_time_s[-1], cfg.usbl_interval_s)
              if cfg.usbl_interval_s > 0 else np.zeros(0))
    t = np.concatenate([t_gnss, t_usbl])
    if not len(t):
        return None
    sigma = np.concatenate([np.full(len(t_gnss), cfg.gnss_sigma_m),
                            np.full(len(t_usbl), cfg.usbl_sigma_m)])
    xy = motion.position(t)[:, :2] + sigma[:, None] * rng.standard_normal((len(t), 2))
    outlier = np.r_[np.zeros(len(t_gnss), bool), rng.random(len(t_usbl)) < cfg.usbl_outlier_prob]
    angle = rng.uniform(0, 2 * np.pi, len(t))
    size = cfg.usbl_outlier_m * rng.uniform(0.5, 1.5, len(t))
    xy[outlier] += (size[:, None] * np.column_stack([np.cos(angle), np.sin(angle)]))[outlier]
    order = np.argsort(t, kind="stable")
    return FixData(t_s=t[order], xy_m=xy[order], sigma_m=sigma[order])


def simulate_depth(cfg: SensorsConfig, motion: Motion, rng: np.random.Generator) -> DepthData:
    t = _times(motion.t_end_s, cfg.depth_rate_hz)
    bias = cfg.depth_bias_m * rng.standard_normal()
    z = motion.z(t) + bias + cfg.depth_noise_m * rng.standard_normal(len(t))
    return DepthData(t_s=t, z_m=z)

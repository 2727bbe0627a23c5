"""Navigation sensors derived from the true motion, each at its own rate with its own errors.

IMU: specific force (reads +g up when level at rest, the convention ahrs expects), angular
rate and magnetic field in the body frame, with constant biases (a hard-iron offset for the
magnetometer) and white noise. DVL: body-frame velocity with a scale error, noise and
bottom-lock dropouts. Depth sensor: world z with a bias and noise.
"""

from __future__ import annotations

import numpy as np

from bathyslam.config import SensorsConfig
from bathyslam.sim.trajectory import GRAVITY_MPS2, Motion
from bathyslam.survey import DepthData, DvlData, ImuData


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


def simulate_dvl(cfg: SensorsConfig, motion: Motion, rng: np.random.Generator) -> DvlData:
    t = _times(motion.t_end_s, cfg.dvl_rate_hz)
    Rt = np.swapaxes(motion.rotation(t), 1, 2)
    v_body = np.einsum("nij,nj->ni", Rt, motion.velocity(t))
    scale = 1.0 + cfg.dvl_scale_error * rng.standard_normal()
    v_meas = scale * v_body + cfg.dvl_noise_mps * rng.standard_normal(v_body.shape)
    valid = bottom_lock(t, cfg.dvl_dropout_per_hour, cfg.dvl_dropout_mean_s, rng)
    v_meas[~valid] = np.nan
    return DvlData(t_s=t, velocity_mps=v_meas, valid=valid)


def simulate_depth(cfg: SensorsConfig, motion: Motion, rng: np.random.Generator) -> DepthData:
    t = _times(motion.t_end_s, cfg.depth_rate_hz)
    bias = cfg.depth_bias_m * rng.standard_normal()
    z = motion.z(t) + bias + cfg.depth_noise_m * rng.standard_normal(len(t))
    return DepthData(t_s=t, z_m=z)

"""Dead reckoning (paper III-A): per-ping poses, 6x6 covariances and travelled distance.

Filter mode: attitude from an INS's own output where the survey carries one, else from the
Madgwick MARG filter of `ahrs` (gyro + accelerometer + magnetometer); position from an
extended Kalman filter over x = [p_world (3), u_body (3)], where the body velocity u is
measured by the DVL, p_z by the depth sensor, and the process model p' = R(q) u uses the
Madgwick attitude as its input (Jacobians in `_predict`). While the DVL has no bottom lock
the filter only predicts, so its covariance grows.

Errors the filter cannot observe (a constant compass error, the DVL scale factor, a slowly
wandering heading) are carried as *consider* terms added to the filter's covariance; see
`DeadReckoning.relative_covariance`. Provided mode uses a dataset's own poses with a
covariance growing with travelled distance. Covariances are in gtsam's Pose3 tangent order
[rotation, translation], expressed in the body frame of the (later) pose.

Either way the track can jump: a filter that regains bottom lock corrects its position in a
step, and a vehicle's own navigation jumps at fixes. `position_jumps` finds those steps;
submaps do not span them, and the covariance of any relative pose across one gains the
jump's size as a sigma (the filter's covariance says nothing about a correction's error).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view
from scipy.spatial.transform import Rotation, Slerp

from bathyslam.config import NavigationConfig
from bathyslam.errors import BathyslamError
from bathyslam.geometry import euler_to_matrix, make_poses, travelled
from bathyslam.survey import Survey

# Madgwick's world frame is x = magnetic north, y = west, z = up; ENU = Rz(+90 deg) of it
_NWU_TO_ENU = Rotation.from_euler("z", 90, degrees=True)
_FLOOR = 1e-10  # keeps covariances positive definite at zero distance
FREE_YAW_RAD = 1.0  # sigma of an odometry edge's relative yaw where heading states carry it
JUMP_WINDOW = 5  # steps either side whose median velocity is the local motion
JUMP_FRAC = 0.5  # ... and a jump departs from it by more than this share of the step too,
# so that sparse pings (seconds apart, speed changing between them) are not jumps


@dataclass(frozen=True)
class DeadReckoning:
    """DR result per ping, plus the error-model terms `relative_covariance` needs."""

    poses: np.ndarray  # (P, 4, 4) T_world_vehicle
    distance_m: np.ndarray  # (P,) travelled distance since the first ping
    random_position_cov: np.ndarray  # (P, 3, 3) world: the filter's (or model's) own part
    deviation_levers: np.ndarray  # (P, 2, 4) d[yaw, p] / d(cos, sin deviation coefficient)
    config: NavigationConfig
    mode: str
    jumps: np.ndarray  # (J,) steps k (ping k to k + 1) where the position jumps, increasing
    jump_sizes_m: np.ndarray  # (J,) how far each departs from the local motion
    jump_variance: np.ndarray  # (P,) sum of the squared jump sizes before each ping
    depth_measured: bool  # the poses' z comes from a depth sensor (provided poses: assumed)

    @cached_property
    def covariances(self) -> np.ndarray:
        """(P, 6, 6) [rot, trans] covariance of each ping, body frame: the error model from
        the start plus the constant errors that cancel in relative poses (compass offset,
        depth sensor bias). Made when first asked for (a run needs only relative ones: 6 s
        for 78,000 pings)."""
        sb2 = np.radians(self.config.heading_bias_sigma_deg) ** 2
        out = np.empty((len(self.poses), 6, 6))
        p0 = self.poses[0, :3, 3]
        for k in range(len(self.poses)):
            cov = self._world_covariance(None, k)
            g = np.concatenate([[1.0], _cross_z(self.poses[k, :3, 3] - p0)])  # d[yaw, p]/d bias
            cov[2:, 2:] += sb2 * np.outer(g, g)
            cov[5, 5] += self.config.depth_bias_sigma_m**2
            out[k] = _to_body(cov, self.poses[k, :3, :3])
        return out

    @property
    def absolute_sigmas(self) -> tuple[float, float | None]:
        """Sigma of what every pose measures absolutely: tilt (rad; gravity, through the
        attitude filter or the vehicle's own) and depth (m; the pressure sensor; None for a
        filter without one, whose z is integrated DVL velocity)."""
        cfg = self.config
        tilt = float(np.radians(cfg.roll_pitch_sigma_deg))
        if not self.depth_measured:
            return tilt, None
        if self.mode == "provided":
            return tilt, cfg.provided_sigma_z_m
        return tilt, float(np.hypot(cfg.depth_sigma_m, cfg.depth_bias_sigma_m))

    def relative(self, i: int, j: int) -> tuple[np.ndarray, np.ndarray]:
        """Relative pose T_i^-1 T_j and its 6x6 covariance (frame j, [rot, trans])."""
        T_ij = np.linalg.solve(self.poses[i], self.poses[j])
        return T_ij, self.relative_covariance(i, j)

    def relative_covariance(self, i: int, j: int, *, scale: bool = True, heading: bool = True
                            ) -> np.ndarray:
        """Covariance of the relative pose from ping i to ping j, in the body frame of j
        (`scale` False: without the DVL scale error, which the graph's batch solve carries
        as a calibration of the whole survey; `heading` False: without the heading error's
        terms and with a free relative yaw, where the graph carries the heading error as
        states of its own, `heading.py`).

        The DR error model, keeping only what does not cancel between two poses of a track:
        - tilt errors of both poses (2 sigma_rp^2 per axis);
        - compass deviation: a heading error e(psi) = a cos(psi) + b sin(psi) that depends
          on the heading (a hard-iron offset does this), a, b ~ N(0, sigma_dev^2). It shifts
          the relative heading by e(psi_j) - e(psi_i) and the position by the integral of
          e(psi) z x dp along the track between i and j (the levers, accumulated per ping);
        - a slowly wandering remainder: heading variance q L, position q L^3 / 3;
        - the growth of the filter's own (random) position covariance from i to j, and the
          DVL scale error along the displacement D (sigma_s^2 D D^T);
        - the track's jumps between i and j, each its size squared on both horizontal axes.
        A constant compass error rotates both poses alike and cancels. In provided mode the
        random part is (sigma_frac * L)^2 horizontally.
        """
        body = _to_body(self._world_covariance(i, j, scale=scale, heading=heading),
                        self.poses[j, :3, :3])
        if not heading:
            body[2, :] = body[:, 2] = 0.0
            body[2, 2] = FREE_YAW_RAD**2
        return body

    def relative_horizontal_sigma(self, i: np.ndarray, j: np.ndarray | int) -> np.ndarray:
        """sqrt of the world-frame horizontal variance (xx + yy) of ping j relative to ping i,
        element by element (j one ping or an array like i, never earlier than i): the same
        model as `relative_covariance`, vectorised for gating."""
        cfg = self.config
        i, j = np.asarray(i, dtype=np.int64), np.asarray(j, dtype=np.int64)
        L = np.abs(self.distance_m[j] - self.distance_m[i])
        D = self.poses[j, :2, 3] - self.poses[i, :2, 3]
        q_psi = np.radians(1.0) ** 2 * cfg.heading_walk_deg2_per_km / 1000.0
        if self.mode == "provided":
            random = 2 * (cfg.provided_sigma_frac * L) ** 2
        else:
            P = self.random_position_cov
            random = np.clip(P[j, 0, 0] + P[j, 1, 1] - P[i, 0, 0] - P[i, 1, 1], 0.0, None)
        g = self.deviation_levers[j] - self.deviation_levers[i]  # (..., 2, 4)
        deviation = (np.radians(cfg.compass_deviation_sigma_deg) ** 2
                     * (g[..., 1:3] ** 2).sum(axis=(-2, -1)))
        var = (random + cfg.dvl_scale_sigma**2 * (D**2).sum(axis=-1) + 2 * q_psi * L**3 / 3.0
               + deviation + 2 * (self.jump_variance[j] - self.jump_variance[i]))
        return np.sqrt(var)

    def _world_covariance(self, i: int | None, j: int, *, scale: bool = True,
                          heading: bool = True) -> np.ndarray:
        """World-frame [rot, trans] covariance of ping j relative to ping i (None: start),
        with the DVL scale error unless `scale` is False and the heading error's yaw and
        deviation terms unless `heading` is False."""
        cfg = self.config
        i0 = 0 if i is None else i
        L = abs(self.distance_m[j] - self.distance_m[i0])
        D = self.poses[j, :3, 3] - self.poses[i0, :3, 3]
        D[2] = 0.0  # depth is measured, so the DVL scale error acts horizontally only
        q_psi = np.radians(1.0) ** 2 * cfg.heading_walk_deg2_per_km / 1000.0  # rad^2 per m
        rp = np.radians(cfg.roll_pitch_sigma_deg) ** 2
        cov = np.zeros((6, 6))
        cov[:3, :3] = np.diag([(1 if i is None else 2) * rp] * 2
                              + [(q_psi * L if heading else 0.0) + _FLOOR])
        if self.mode == "provided":
            random = np.diag([(cfg.provided_sigma_frac * L) ** 2] * 2 + [cfg.provided_sigma_z_m**2])
        elif i is None:
            random = self.random_position_cov[j]
        else:
            random = _psd(self.random_position_cov[j] - self.random_position_cov[i])
        horizontal = q_psi * L**3 / 3.0 + self.jump_variance[j] - self.jump_variance[i0]
        cov[3:, 3:] = (random + (cfg.dvl_scale_sigma**2 if scale else 0.0) * np.outer(D, D)
                       + np.diag([horizontal, horizontal, 0.0]) + _FLOOR * np.eye(3))
        if heading:
            g = self.deviation_levers[j] - (0.0 if i is None else self.deviation_levers[i])
            cov[2:, 2:] += np.radians(cfg.compass_deviation_sigma_deg) ** 2 * (g.T @ g)
        return cov


def _psd(C: np.ndarray) -> np.ndarray:
    """Symmetric positive semi-definite part of C (clips negative eigenvalues)."""
    w, V = np.linalg.eigh(0.5 * (C + C.T))
    return (V * np.clip(w, 0.0, None)) @ V.T


def _to_body(cov_world: np.ndarray, R_world_body: np.ndarray) -> np.ndarray:
    """Rotate a world-frame [rot, trans] covariance into the body frame."""
    J = np.zeros((6, 6))
    J[:3, :3] = J[3:, 3:] = R_world_body.T
    return J @ cov_world @ J.T


def held_dvl_velocity(dvl, t_s: np.ndarray) -> np.ndarray:
    """DVL body velocity at times t_s: the latest valid fix, held through dropouts."""
    valid = np.flatnonzero(dvl.valid)
    if not valid.size:
        return np.zeros((len(t_s), 3))
    k = np.searchsorted(dvl.t_s[valid], t_s, side="right") - 1
    return dvl.velocity_mps[valid[np.clip(k, 0, None)]]


def madgwick_attitude(survey: Survey, cfg: NavigationConfig) -> tuple[np.ndarray, Rotation]:
    """Times and attitudes R_enu_body from the ahrs Madgwick MARG filter.

    The accelerometer is first corrected for the centripetal term omega x v (with the DVL
    velocity), which would otherwise tilt the gravity reference in every turn.
    """
    from ahrs.filters import Madgwick

    imu = survey.imu
    acc = imu.accel_mps2 - np.cross(imu.gyro_rps, held_dvl_velocity(survey.dvl, imu.t_s))
    t, gyr, acc, mag = block_average(cfg.attitude_rate_hz, imu.t_s, imu.gyro_rps, acc, imu.mag_ut)
    filt = Madgwick(frequency=cfg.attitude_rate_hz, gain=cfg.madgwick_gain)
    q = initial_attitude_nwu(acc[0], mag[0])
    Q = np.empty((len(t), 4))
    Q[0] = q
    dt = np.diff(t)
    for k in range(1, len(t)):
        filt.Dt = dt[k - 1]
        q = filt.updateMARG(q, gyr=gyr[k], acc=acc[k], mag=mag[k])
        Q[k] = q
    if not np.all(np.isfinite(Q)):
        bad = int(np.argmax(~np.isfinite(Q).all(axis=1)))
        raise BathyslamError(f"attitude filter diverged (NaN) at t = {t[bad]:.3f} s: "
                             "check the IMU/magnetometer data")
    R_nwu = Rotation.from_quat(Q[:, [1, 2, 3, 0]])
    declination = Rotation.from_euler("z", -cfg.magnetic_declination_deg, degrees=True)
    return t, declination * _NWU_TO_ENU * R_nwu


def sensor_attitude(survey: Survey) -> tuple[np.ndarray, Rotation]:
    """Times and attitudes R_enu_body of the survey's attitude sensor (an INS's output)."""
    att = survey.attitude
    R = euler_to_matrix(att.rpy_rad[:, 0], att.rpy_rad[:, 1], att.rpy_rad[:, 2])
    return att.t_s, Rotation.from_matrix(R)


def block_average(rate_hz: float, t: np.ndarray, *series: np.ndarray):
    """Average consecutive samples into blocks at about `rate_hz` (no-op if already slower).

    The Madgwick update is a Python call per sample; the vehicle's attitude changes over
    seconds, so filtering 10 Hz block means loses nothing and is several times faster.
    """
    n = max(1, int(round(1.0 / (rate_hz * float(np.median(np.diff(t)))))))
    m = len(t) // n
    if n == 1 or m < 2:
        return (t, *series)
    return tuple(a[: m * n].reshape(m, n, *a.shape[1:]).mean(axis=1) for a in (t, *series))


def initial_attitude_nwu(accel: np.ndarray, mag: np.ndarray) -> np.ndarray:
    """Tilt-compensated compass: quaternion [w, x, y, z] of R_nwu_body from one sample."""
    up = accel / np.linalg.norm(accel)
    north = mag - (mag @ up) * up
    north /= np.linalg.norm(north)
    west = np.cross(up, north)
    R = np.vstack([north, west, up])  # rows: world axes in body coordinates
    x, y, z, w = Rotation.from_matrix(R).as_quat()
    return np.array([w, x, y, z])


START_FIX_S = 10.0  # a fix this close to the first ping in time is where dead reckoning starts


def _initial_position(survey: Survey) -> np.ndarray:
    """Where dead reckoning starts: the navigation the file carries, a fix at the first
    ping, or else the origin at the first depth reading."""
    z0 = float(survey.depth.z_m[0]) if survey.depth is not None else 0.0
    fixes = survey.fixes
    if survey.provided_poses is not None:
        return survey.provided_poses[0, :3, 3].copy()
    if fixes is not None and abs(fixes.t_s[0] - survey.ping_time_s[0]) <= START_FIX_S:
        return np.array([*fixes.xy_m[0], z0])
    return np.array([0.0, 0.0, z0])


def _predict(x, P, R, dt, q):
    """EKF prediction of x = [p, u] over dt with p' = R u, u' = white noise (density q^2)."""
    F = np.eye(6)
    F[:3, 3:] = R * dt
    x = F @ x
    Q = np.zeros((6, 6))
    Q[:3, :3] = (q * q * dt**3 / 3.0) * np.eye(3)
    Q[:3, 3:] = (q * q * dt**2 / 2.0) * R
    Q[3:, :3] = Q[:3, 3:].T
    Q[3:, 3:] = (q * q * dt) * np.eye(3)
    return x, F @ P @ F.T + Q


def _update(x, P, H, z, Rm):
    S = H @ P @ H.T + Rm
    K = np.linalg.solve(S, H @ P).T
    x = x + K @ (z - H @ x)
    I_KH = np.eye(6) - K @ H
    return x, I_KH @ P @ I_KH.T + K @ Rm @ K.T  # Joseph form: stays symmetric PSD


def _filter_positions(survey: Survey, attitude: Slerp, cfg: NavigationConfig):
    """Run the position EKF over DVL, depth and ping events; states at the pings."""
    dvl, depth = survey.dvl, survey.depth
    times = [survey.ping_time_s, dvl.t_s]
    kinds = [np.zeros(survey.n_pings, int), np.ones(len(dvl.t_s), int)]
    if depth is not None:
        times.append(depth.t_s)
        kinds.append(np.full(len(depth.t_s), 2))
    t_all, kind = np.concatenate(times), np.concatenate(kinds)
    index = np.concatenate([np.arange(len(t)) for t in times])
    order = np.lexsort((kind, t_all))
    t_all, kind, index = t_all[order], kind[order], index[order]
    t_mid = np.concatenate([[t_all[0]], 0.5 * (t_all[1:] + t_all[:-1])])
    t_mid = np.clip(t_mid, attitude.times[0], attitude.times[-1])
    R_mid = attitude(t_mid).as_matrix()

    first_valid = np.flatnonzero(dvl.valid)
    u0 = dvl.velocity_mps[first_valid[0]] if first_valid.size else np.zeros(3)
    x = np.concatenate([_initial_position(survey), u0])
    P = np.diag([cfg.initial_position_sigma_m**2] * 3 + [0.1**2] * 3)
    H_dvl = np.hstack([np.zeros((3, 3)), np.eye(3)])
    R_dvl = cfg.dvl_sigma_mps**2 * np.eye(3)
    H_depth = np.zeros((1, 6))
    H_depth[0, 2] = 1.0
    R_depth = np.array([[cfg.depth_sigma_m**2]])
    q = cfg.velocity_walk_mps_per_sqrt_s
    pos = np.empty((survey.n_pings, 3))
    cov = np.empty((survey.n_pings, 3, 3))
    t_prev = t_all[0]
    for n in range(len(t_all)):
        dt = t_all[n] - t_prev
        if dt > 0:
            x, P = _predict(x, P, R_mid[n], dt, q)
            t_prev = t_all[n]
        k, i = kind[n], index[n]
        if k == 1 and dvl.valid[i]:
            x, P = _update(x, P, H_dvl, dvl.velocity_mps[i], R_dvl)
        elif k == 2:
            x, P = _update(x, P, H_depth, depth.z_m[i:i + 1], R_depth)
        elif k == 0:
            pos[i], cov[i] = x[:3], P[:3, :3]
    return pos, cov


def _cross_z(v: np.ndarray) -> np.ndarray:
    """z x v for vectors (..., 3): the position change per radian of yaw."""
    return np.stack([-v[..., 1], v[..., 0], np.zeros_like(v[..., 0])], axis=-1)


def deviation_levers(poses: np.ndarray) -> np.ndarray:
    """(P, 2, 4): d[yaw, p] of each ping per unit cos/sin compass-deviation coefficient."""
    yaw = np.arctan2(poses[:, 1, 0], poses[:, 0, 0])
    dp = np.diff(poses[:, :3, 3], axis=0)
    mid = yaw[:-1] + 0.5 * np.angle(np.exp(1j * (yaw[1:] - yaw[:-1])))
    out = np.zeros((len(poses), 2, 4))
    for c, trig in enumerate((np.cos, np.sin)):
        out[:, c, 0] = trig(yaw)
        out[1:, c, 1:] = np.cumsum(trig(mid)[:, None] * _cross_z(dp), axis=0)
    return out


def position_jumps(poses: np.ndarray, t_s: np.ndarray, jump_m: float
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Steps k (ping k to k + 1) whose horizontal displacement departs from the local motion
    (the median velocity of the JUMP_WINDOW steps either side, times the step's duration) by
    more than `jump_m` and by more than JUMP_FRAC of that motion; and by how much (m).
    `jump_m` 0 finds none."""
    step = np.diff(poses[:, :2, 3], axis=0)
    if jump_m <= 0 or len(step) < 2:
        return np.zeros(0, dtype=np.int64), np.zeros(0)
    dt = np.maximum(np.diff(t_s), 0.0)
    velocity = step / np.maximum(dt, 1e-9)[:, None]
    w = JUMP_WINDOW
    around = sliding_window_view(np.pad(velocity, ((w, w), (0, 0)), mode="edge"), 2 * w + 1, axis=0)
    expected = np.median(np.delete(around, w, axis=2), axis=2) * dt[:, None]
    off = np.linalg.norm(step - expected, axis=1)
    jumps = np.flatnonzero((off > jump_m) & (off > JUMP_FRAC * np.linalg.norm(expected, axis=1)))
    return jumps, off[jumps]


def dead_reckon(survey: Survey, cfg: NavigationConfig) -> DeadReckoning:
    """Dead-reckoned pose, covariance and distance for every ping of the survey."""
    if survey.n_pings < 2:
        raise BathyslamError(f"survey {survey.meta.get('name', '')!r} has {survey.n_pings} "
                             "ping(s): dead reckoning needs at least 2")
    has_sensors = survey.imu is not None and survey.dvl is not None
    mode = cfg.mode
    if mode == "auto":
        mode = "filter" if has_sensors else "provided"
    if mode == "filter" and not has_sensors:
        raise BathyslamError("navigation.mode=filter needs IMU and DVL data in the survey")
    if mode == "provided" and survey.provided_poses is None:
        raise BathyslamError("survey has neither IMU+DVL data nor provided poses: "
                             "nothing to dead-reckon from")
    if mode == "filter":
        slerp = Slerp(*(sensor_attitude(survey) if survey.attitude is not None
                        else madgwick_attitude(survey, cfg)))
        t_ping = np.clip(survey.ping_time_s, slerp.times[0], slerp.times[-1])
        positions, random_cov = _filter_positions(survey, slerp, cfg)
        poses = make_poses(slerp(t_ping).as_matrix(), positions)
    else:
        poses = survey.provided_poses.copy()
        random_cov = np.zeros((survey.n_pings, 3, 3))
        random_cov[:] = np.diag([0.0, 0.0, cfg.provided_sigma_z_m**2])
    distance = travelled(poses[:, :3, 3])
    jumps, sizes = position_jumps(poses, survey.ping_time_s, cfg.jump_m)
    variance = np.zeros(survey.n_pings)
    np.add.at(variance, jumps + 1, sizes**2)
    return DeadReckoning(poses=poses, distance_m=distance, random_position_cov=random_cov,
                         deviation_levers=deviation_levers(poses), config=cfg, mode=mode,
                         jumps=jumps, jump_sizes_m=sizes, jump_variance=np.cumsum(variance),
                         depth_measured=mode == "provided" or survey.depth is not None)


def integrate_dvl_gyro(survey: Survey) -> np.ndarray:
    """Baseline: gyro-integrated attitude (from a compass start) and DVL dead reckoning.

    No filtering: the last valid DVL velocity is held through dropouts and z comes from
    the integration alone. Returns poses (P, 4, 4) at the pings.
    """
    imu, dvl = survey.imu, survey.dvl
    q0 = initial_attitude_nwu(imu.accel_mps2[0], imu.mag_ut[0])
    R0 = _NWU_TO_ENU * Rotation.from_quat(q0[[1, 2, 3, 0]])
    dt = np.diff(imu.t_s)
    w_mid = 0.5 * (imu.gyro_rps[1:] + imu.gyro_rps[:-1])
    Rs = [R0]
    for step in Rotation.from_rotvec(w_mid * dt[:, None]):
        Rs.append(Rs[-1] * step)
    slerp = Slerp(imu.t_s, Rotation.concatenate(Rs))
    t_dvl = np.clip(dvl.t_s, imu.t_s[0], imu.t_s[-1])
    v_body = held_dvl_velocity(dvl, dvl.t_s)
    v_world = np.einsum("nij,nj->ni", slerp(t_dvl).as_matrix(), v_body)
    steps = 0.5 * (v_world[1:] + v_world[:-1]) * np.diff(dvl.t_s)[:, None]
    p = _initial_position(survey) + np.vstack([np.zeros(3), np.cumsum(steps, axis=0)])
    t_ping = np.clip(survey.ping_time_s, dvl.t_s[0], dvl.t_s[-1])
    pos = np.stack([np.interp(t_ping, dvl.t_s, p[:, c]) for c in range(3)], axis=1)
    t_ping_imu = np.clip(survey.ping_time_s, imu.t_s[0], imu.t_s[-1])
    return make_poses(slerp(t_ping_imu).as_matrix(), pos)

"""True vehicle motion: a steered lawnmower survey with cross lines, as smooth splines.

A pure-pursuit steering loop with a turn-rate limit follows the planned route (lines, turns,
cross lines at other headings), which gives realistic turns. Heading, attitude and depth are
then cubic splines, and x-y is a Hermite spline of the integrated velocity, so positions,
velocities, accelerations and angular rates are mutually consistent: the IMU and DVL derived
from them integrate back to the same trajectory.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicHermiteSpline, CubicSpline
from scipy.ndimage import gaussian_filter1d

from bathyslam.config import TrajectoryConfig
from bathyslam.geometry import euler_to_matrix, make_poses

GRAVITY_MPS2 = 9.80665


def plan_route(cfg: TrajectoryConfig) -> np.ndarray:
    """Waypoints (W, 2) of the survey: lawnmower lines, then cross lines through the centre."""
    a = math.radians(cfg.line_heading_deg)
    u, n = np.array([math.cos(a), math.sin(a)]), np.array([-math.sin(a), math.cos(a)])
    points = []
    for i in range(cfg.n_lines):
        start, end = i * cfg.line_spacing_m * n, i * cfg.line_spacing_m * n + cfg.line_length_m * u
        points += [start, end] if i % 2 == 0 else [end, start]
    corners = np.array([0 * u, cfg.line_length_m * u,
                        (cfg.n_lines - 1) * cfg.line_spacing_m * n,
                        (cfg.n_lines - 1) * cfg.line_spacing_m * n + cfg.line_length_m * u])
    centre = corners.mean(axis=0)
    run_in = 2.5 * cfg.turn_radius_m
    for rel in cfg.cross_line_headings_deg:
        b = a + math.radians(rel)
        ub = np.array([math.cos(b), math.sin(b)])
        half = np.abs((corners - centre) @ ub).max()
        ends = [centre - half * ub, centre + half * ub]
        if np.linalg.norm(ends[1] - points[-1]) < np.linalg.norm(ends[0] - points[-1]):
            ends.reverse()
            ub = -ub
        points += [ends[0] - run_in * ub, ends[0], ends[1]]
    return np.array(points)


def _steer(route: np.ndarray, speed, cfg: TrajectoryConfig) -> tuple[np.ndarray, np.ndarray]:
    """Pure pursuit along the route polyline; returns control times and unwrapped headings."""
    seg = np.diff(route, axis=0)
    seg_len = np.linalg.norm(seg, axis=1)
    s_start = np.concatenate([[0.0], np.cumsum(seg_len)])
    total = s_start[-1]
    dirs = seg / seg_len[:, None]
    lookahead = 1.5 * cfg.turn_radius_m
    max_rate = 1.0 / (0.8 * cfg.turn_radius_m)  # per metre travelled
    dt = 1.0 / cfg.control_rate_hz

    def point_at(s: float) -> tuple[float, float]:
        k = min(int(np.searchsorted(s_start, s, side="right")) - 1, len(seg) - 1)
        r = s - s_start[k]
        return route[k, 0] + r * dirs[k, 0], route[k, 1] + r * dirs[k, 1]

    x, y = float(route[0, 0]), float(route[0, 1])
    psi = math.atan2(dirs[0, 1], dirs[0, 0])
    k, s_v, t = 0, 0.0, 0.0
    times, headings = [t], [psi]
    while s_v < total - 1e-6:
        # progress along the route: project onto the current or next segment
        best = None
        for j in (k, min(k + 1, len(seg) - 1)):
            r = (x - route[j, 0]) * dirs[j, 0] + (y - route[j, 1]) * dirs[j, 1]
            r = min(max(r, 0.0), seg_len[j])
            px, py = route[j, 0] + r * dirs[j, 0], route[j, 1] + r * dirs[j, 1]
            d2 = (x - px) ** 2 + (y - py) ** 2
            if best is None or d2 < best[0] - 1e-9 or (j > k and d2 < best[0] + 1.0):
                best = (d2, j, s_start[j] + r)
        _, k, s_v = best
        near_end = (x - route[-1, 0]) ** 2 + (y - route[-1, 1]) ** 2 < lookahead**2
        if s_v >= total - 0.5 * lookahead and near_end:
            break
        tx, ty = point_at(min(s_v + lookahead, total))
        err = math.atan2(ty - y, tx - x) - psi
        err = (err + math.pi) % (2 * math.pi) - math.pi
        v = float(speed(t))
        rate = max(-max_rate * v, min(max_rate * v, 2.0 * err))
        psi += rate * dt
        x += v * math.cos(psi) * dt
        y += v * math.sin(psi) * dt
        t += dt
        times.append(t)
        headings.append(psi)
        if t > 50.0 * total / v + 3600.0:
            raise RuntimeError("trajectory steering did not reach the end of the route")
    return np.array(times), np.array(headings)


def speed_profile(params: tuple, t: np.ndarray, derivative: int = 0) -> np.ndarray:
    """Speed (or its time derivative) of two slow sinusoids around the nominal speed."""
    v0, amp, w1, p1, w2, p2 = params
    if derivative == 0:
        return v0 * (1 + amp * (0.6 * np.sin(w1 * t + p1) + 0.4 * np.sin(w2 * t + p2)))
    return v0 * amp * (0.6 * w1 * np.cos(w1 * t + p1) + 0.4 * w2 * np.cos(w2 * t + p2))


@dataclass(frozen=True)
class Motion:
    """Ground-truth motion; every method takes an array of times (s) and is vectorised."""

    t_end_s: float
    start_xy: np.ndarray
    yaw: CubicSpline
    pitch: CubicSpline
    roll: CubicSpline
    z: CubicSpline
    x: CubicHermiteSpline
    y: CubicHermiteSpline
    speed_params: tuple  # (v0, amp, w1, p1, w2, p2)

    def speed(self, t: np.ndarray, derivative: int = 0) -> np.ndarray:
        return speed_profile(self.speed_params, t, derivative)

    def position(self, t: np.ndarray) -> np.ndarray:
        return np.stack([self.x(t), self.y(t), self.z(t)], axis=-1)

    def rotation(self, t: np.ndarray) -> np.ndarray:
        return euler_to_matrix(self.roll(t), self.pitch(t), self.yaw(t))

    def poses(self, t: np.ndarray) -> np.ndarray:
        return make_poses(self.rotation(t), self.position(t))

    def velocity(self, t: np.ndarray) -> np.ndarray:
        v, psi = self.speed(t), self.yaw(t)
        return np.stack([v * np.cos(psi), v * np.sin(psi), self.z(t, 1)], axis=-1)

    def acceleration(self, t: np.ndarray) -> np.ndarray:
        v, dv, psi, dpsi = self.speed(t), self.speed(t, 1), self.yaw(t), self.yaw(t, 1)
        return np.stack([dv * np.cos(psi) - v * dpsi * np.sin(psi),
                         dv * np.sin(psi) + v * dpsi * np.cos(psi), self.z(t, 2)], axis=-1)

    def body_rates(self, t: np.ndarray) -> np.ndarray:
        """Angular velocity in the body frame (rad/s) from ZYX Euler angle rates."""
        phi, theta = self.roll(t), self.pitch(t)
        dphi, dtheta, dpsi = self.roll(t, 1), self.pitch(t, 1), self.yaw(t, 1)
        return np.stack([dphi - dpsi * np.sin(theta),
                         dtheta * np.cos(phi) + dpsi * np.cos(theta) * np.sin(phi),
                         -dtheta * np.sin(phi) + dpsi * np.cos(theta) * np.cos(phi)], axis=-1)


def simulate_motion(cfg: TrajectoryConfig, terrain_height, rng: np.random.Generator,
                    fine_rate_hz: float) -> Motion:
    """Steer the route and build the spline motion; `terrain_height(x, y)` sets AUV depth."""
    w = 2 * np.pi / rng.uniform(80, 200, 2)
    speed_params = (cfg.speed_mps, cfg.speed_variation, w[0], rng.uniform(0, 6.3), w[1],
                    rng.uniform(0, 6.3))

    def speed(t):
        return speed_profile(speed_params, t)

    route = plan_route(cfg)
    t_c, psi_c = _steer(route, speed, cfg)
    yaw = CubicSpline(t_c, psi_c)
    t_end = float(t_c[-1])

    # integrate x-y at the fine rate with the analytic speed and the heading spline
    t_f = np.arange(0.0, t_end, 1.0 / fine_rate_hz)
    v_f = speed(t_f)
    vx, vy = v_f * np.cos(yaw(t_f)), v_f * np.sin(yaw(t_f))
    dt = np.diff(t_f)
    x_f = route[0, 0] + np.concatenate([[0.0], np.cumsum(0.5 * (vx[1:] + vx[:-1]) * dt)])
    y_f = route[0, 1] + np.concatenate([[0.0], np.cumsum(0.5 * (vy[1:] + vy[:-1]) * dt)])
    x, y = CubicHermiteSpline(t_f, x_f, vx), CubicHermiteSpline(t_f, y_f, vy)

    # depth: AUV follows the terrain slowly at constant altitude; a boat heaves at the surface
    if cfg.vehicle == "auv":
        floor = terrain_height(x(t_c), y(t_c))
        z_c = gaussian_filter1d(floor, cfg.altitude_smoothing_s * cfg.control_rate_hz,
                                mode="nearest") + cfg.altitude_m
        climb = np.gradient(z_c, t_c) / speed(t_c)
        pitch_mean = -np.arctan(climb)
    else:
        z_c = cfg.heave_amplitude_m * np.sin(2 * np.pi * t_c / 6.0 + rng.uniform(0, 6.3))
        pitch_mean = np.zeros_like(t_c)

    def oscillation(amp_deg: float, period: float) -> np.ndarray:
        periods = period * np.array([1.0, rng.uniform(1.6, 2.4)])
        phases = rng.uniform(0, 2 * np.pi, 2)
        return math.radians(amp_deg) * (0.75 * np.sin(2 * np.pi * t_c / periods[0] + phases[0])
                                        + 0.25 * np.sin(2 * np.pi * t_c / periods[1] + phases[1]))

    roll = CubicSpline(t_c, oscillation(cfg.roll_amplitude_deg, cfg.roll_period_s))
    pitch = CubicSpline(t_c, pitch_mean + oscillation(cfg.pitch_amplitude_deg, cfg.pitch_period_s))
    return Motion(t_end_s=t_end, start_xy=route[0].copy(), yaw=yaw, pitch=pitch, roll=roll,
                  z=CubicSpline(t_c, z_c), x=x, y=y, speed_params=speed_params)


def route_bounds(cfg: TrajectoryConfig) -> tuple[float, float, float, float]:
    """x-y bounding box of the planned route plus a turn allowance."""
    route = plan_route(cfg)
    pad = 3 * cfg.turn_radius_m
    return (route[:, 0].min() - pad, route[:, 0].max() + pad,
            route[:, 1].min() - pad, route[:, 1].max() + pad)


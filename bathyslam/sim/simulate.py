"""Assemble a synthetic survey: terrain -> true motion -> pings and sensors, all seeded."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from bathyslam.config import SimulationConfig
from bathyslam.errors import ConfigError
from bathyslam.sim.mbes import simulate_pings
from bathyslam.sim.sensors import (simulate_depth, simulate_dvl, simulate_fixes, simulate_imu,
                                   simulate_ins)
from bathyslam.sim.terrain import Terrain, make_terrain
from bathyslam.sim.trajectory import Motion, route_bounds, simulate_motion
from bathyslam.survey import Survey
from bathyslam.truth import Truth


@dataclass(frozen=True)
class SimulationResult:
    """The survey plus what only a simulator knows (the true poses of its pings, the seabed
    and the continuous motion)."""

    survey: Survey
    truth: Truth
    terrain: Terrain
    motion: Motion


def scaled(cfg: SimulationConfig) -> SimulationConfig:
    """Apply `scale` (an area factor): more and longer lines, same density and speed."""
    if cfg.scale == 1.0:
        return cfg
    k = math.sqrt(cfg.scale)
    traj = cfg.trajectory.model_copy(update={
        "n_lines": max(1, round(cfg.trajectory.n_lines * k)),
        "line_length_m": cfg.trajectory.line_length_m * k,
    })
    return cfg.model_copy(update={"trajectory": traj})


def simulate(cfg: SimulationConfig, seed: int, name: str = "synthetic") -> SimulationResult:
    """Simulate a full survey with ground truth; the same (cfg, seed) gives the same arrays."""
    cfg = scaled(cfg)
    # streams by index: a new one appended leaves the earlier ones (and their surveys) as they were
    rng_terrain, rng_motion, rng_mbes, rng_imu, rng_dvl, rng_depth, rng_ins, rng_fixes = (
        np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(8))
    terrain = make_terrain(cfg.terrain, route_bounds(cfg.trajectory), rng_terrain)
    motion = simulate_motion(cfg.trajectory, terrain.height, rng_motion, cfg.sensors.imu_rate_hz)
    ping_time_s = np.arange(int(motion.t_end_s * cfg.mbes.ping_rate_hz)) / cfg.mbes.ping_rate_hz
    _check_on_grid(terrain, motion.poses(ping_time_s)[:, :2, 3], cfg)
    soundings, offsets, stats = simulate_pings(cfg.mbes, motion, terrain, ping_time_s, rng_mbes)
    survey = Survey(
        ping_time_s=ping_time_s,
        soundings=soundings,
        ping_offsets=offsets,
        imu=simulate_imu(cfg.sensors, motion, rng_imu),
        dvl=simulate_dvl(cfg.sensors, motion, rng_dvl),
        depth=simulate_depth(cfg.sensors, motion, rng_depth),
        attitude=(simulate_ins(cfg.sensors, motion, rng_ins) if cfg.sensors.heading_source == "ins"
                  else None),
        fixes=simulate_fixes(cfg.fixes, motion, ping_time_s, rng_fixes),
        meta={"name": name, "source": "bathyslam simulator", "seed": seed,
              "vertical_reference": "sea surface (simulated)",
              "simulation": cfg.model_dump(mode="json"), "mbes_stats": stats},
    )
    return SimulationResult(survey=survey, truth=Truth(poses=motion.poses(ping_time_s)),
                            terrain=terrain, motion=motion)


def _check_on_grid(terrain: Terrain, track_xy: np.ndarray, cfg: SimulationConfig) -> None:
    """A survey over a real grid must stay over its data (outside it the seabed is made up)."""
    off = ~terrain.covers(track_xy[:, 0], track_xy[:, 1])
    if off.any():
        raise ConfigError(f"simulation.trajectory: {100 * off.mean():.1f} % of the track leaves "
                          f"the data of {cfg.terrain.grid_path}; shorten line_length_m or n_lines "
                          "(or turn line_heading_deg along the grid)")

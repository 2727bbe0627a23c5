"""Multibeam echosounder: an across-track fan ray-cast exactly against the terrain.

Each beam's first intersection with z = h(x, y) is bracketed by marching along the ray and
refined by the Illinois (modified regula falsi) method to well under a millimetre. Noise and
artefacts (range noise, dropouts, spikes, refraction-like outer-beam bias, attitude latency)
are applied afterwards; soundings are reported in the vehicle frame, as a sonar does.
"""

from __future__ import annotations

import numpy as np

from bathyslam.config import MbesConfig
from bathyslam.sim.terrain import Terrain
from bathyslam.sim.trajectory import Motion

TOLERANCE_M = 1e-5  # vertical residual at which a ray is considered to have hit
MAX_ITERATIONS = 60


def beam_angles(cfg: MbesConfig) -> np.ndarray:
    """Across-track beam angles (rad) from starboard to port, 0 = straight down."""
    half = np.radians(cfg.swath_deg) / 2
    return np.linspace(-half, half, cfg.n_beams)


def beam_directions(angles: np.ndarray) -> np.ndarray:
    """Unit beam directions in the vehicle frame (B, 3): y left, z up, fan in the y-z plane."""
    return np.stack([np.zeros_like(angles), np.sin(angles), -np.cos(angles)], axis=-1)


def cast_rays(terrain: Terrain, origins: np.ndarray, dirs: np.ndarray,
              max_range_m: float) -> np.ndarray:
    """Range to the first seabed hit for rays origins (R, 3) + r dirs (R, 3); NaN if none."""
    def f(idx: np.ndarray, r: np.ndarray) -> np.ndarray:
        o, d = origins[idx], dirs[idx]
        p = o + r[:, None] * d
        return p[:, 2] - terrain.height(p[:, 0], p[:, 1])

    n = len(origins)
    all_idx = np.arange(n)
    ranges = np.full(n, np.nan)
    f0 = f(all_idx, np.zeros(n))
    ok = f0 > 0  # the sonar must be above the seabed
    # march: step a quarter of the flat-seabed range until the ray is below the seabed
    down = np.maximum(-dirs[:, 2], 1e-3)
    step = 0.25 * np.maximum(f0, 0.1) / down
    lo, flo = np.zeros(n), f0.copy()
    hi, fhi = np.full(n, np.nan), np.full(n, np.nan)
    active = all_idx[ok]
    r = lo.copy()
    while active.size:
        r[active] += step[active]
        within = r[active] <= max_range_m
        active = active[within]
        if not active.size:
            break
        fr = f(active, r[active])
        hit = fr <= 0
        hi[active[hit]], fhi[active[hit]] = r[active[hit]], fr[hit]
        keep = active[~hit]
        lo[keep], flo[keep] = r[keep], fr[~hit]
        active = keep
    # refine every bracketed ray by the Illinois method
    active = np.flatnonzero(np.isfinite(hi))
    a, fa, b, fb = lo[active], flo[active], hi[active], fhi[active]
    side = np.zeros(active.size, dtype=np.int8)
    for _ in range(MAX_ITERATIONS):
        c = b - fb * (b - a) / (fb - fa)
        fc = f(active, c)
        done = np.abs(fc) < TOLERANCE_M
        ranges[active[done]] = c[done]
        same = np.sign(fc) == np.sign(fb)
        # Illinois: halve the stale end's value when the same end is kept twice
        fa = np.where(same, np.where(side == 1, fa / 2, fa), fb)
        a = np.where(same, a, b)
        side = np.where(same, 1, -1).astype(np.int8)
        b, fb = c, fc
        keep = ~done
        active, a, fa, b, fb, side = active[keep], a[keep], fa[keep], b[keep], fb[keep], side[keep]
        if not active.size:
            break
    ranges[active] = b  # any leftovers (not expected) keep their best estimate
    return ranges


def simulate_pings(cfg: MbesConfig, motion: Motion, terrain: Terrain, ping_time_s: np.ndarray,
                   rng: np.random.Generator, chunk_pings: int = 2000
                   ) -> tuple[np.ndarray, np.ndarray, dict]:
    """Vehicle-frame soundings (N, 3) and ping offsets (P + 1,) for the given ping times."""
    angles = beam_angles(cfg)
    dirs_v = beam_directions(angles)
    half = np.radians(cfg.swath_deg) / 2
    n_beams = len(angles)
    chunks, counts = [], []
    stats = {"no_return": 0, "dropouts": 0, "outliers": 0}
    for start in range(0, len(ping_time_s), chunk_pings):
        t = ping_time_s[start:start + chunk_pings]
        # the sonar fires with the attitude of `latency` ago; the pose is logged at t
        R_sonar = motion.rotation(t - cfg.attitude_latency_s)
        origins = np.repeat(motion.position(t), n_beams, axis=0)
        dirs_w = np.einsum("pij,bj->pbi", R_sonar, dirs_v).reshape(-1, 3)
        r = cast_rays(terrain, origins, dirs_w, cfg.max_range_m).reshape(len(t), n_beams)
        valid = np.isfinite(r)
        stats["no_return"] += int((~valid).sum())
        # measurement errors: range noise, refraction-like outer-beam bias, spikes, dropouts
        r = r * (1 + cfg.range_noise_frac * rng.standard_normal(r.shape))
        r = r * (1 + cfg.refraction_bias_frac * (angles / half) ** 2)
        spikes = rng.random(r.shape) < cfg.outlier_prob
        r = np.where(spikes,
                     r * (1 + rng.choice([-1, 1], r.shape) * rng.uniform(0.1, 0.4, r.shape)), r)
        dropped = rng.random(r.shape) < cfg.dropout_prob
        stats["outliers"] += int((spikes & valid & ~dropped).sum())
        stats["dropouts"] += int((dropped & valid).sum())
        keep = valid & ~dropped
        pts = r[:, :, None] * dirs_v[None, :, :]
        chunks.append(pts[keep])
        counts.append(keep.sum(axis=1))
    soundings = np.concatenate(chunks) if chunks else np.zeros((0, 3))
    counts = np.concatenate(counts) if counts else np.zeros(0, dtype=np.int64)
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    return soundings, offsets, stats

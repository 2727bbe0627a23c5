"""The corrected map (docs/design.md, Pose graph and Evaluation): every ping's pose from the
keyframe corrections, re-georeferenced soundings, map consistency error and depth images.

A ping between keyframes a and b is carried from each by its DR motion (C_a T_dr, C_b T_dr
with C_k = T_opt_k T_dr_k^-1) and the two are blended by SE(3) geodesic interpolation at
the ping's share of the distance from a to b, so the result is continuous and exact at the
keyframes. The consistency error needs no ground truth: on a grid, for every cell seen by
two or more survey lines, the spread (standard deviation) of the lines' mean depths.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bathyslam.config import MappingConfig
from bathyslam.geometry import extent, height_grid, se3_exp, se3_log, wrap_angle
from bathyslam.io.ply import write_ply
from bathyslam.outputs import atomic_path
from bathyslam.survey import Survey


def correct_poses(dr_poses: np.ndarray, distance_m: np.ndarray, kf_pings: np.ndarray,
                  kf_optimised: np.ndarray) -> np.ndarray:
    """Optimised pose of every ping (P, 4, 4) from the keyframes' optimised poses (the DR
    poses when there are no keyframes)."""
    if len(kf_pings) == 0:
        return dr_poses.copy()
    C = kf_optimised @ np.linalg.inv(dr_poses[kf_pings])  # (K, 4, 4) left corrections
    p = np.arange(len(dr_poses))
    a = np.clip(np.searchsorted(kf_pings, p, side="right") - 1, 0, len(kf_pings) - 1)
    b = np.minimum(a + 1, len(kf_pings) - 1)
    span = distance_m[kf_pings[b]] - distance_m[kf_pings[a]]
    alpha = np.clip((distance_m - distance_m[kf_pings[a]]) / np.where(span > 0, span, 1.0), 0, 1)
    alpha = np.where(span > 0, alpha, 0.0)
    A = C[a] @ dr_poses
    B = C[b] @ dr_poses
    return A @ se3_exp(alpha[:, None] * se3_log(np.linalg.solve(A, B)))


def survey_lines(poses: np.ndarray, distance_m: np.ndarray, cfg: MappingConfig,
                 half_size_m: float) -> np.ndarray:
    """Line id per ping (-1 in turns): runs of pings whose heading changes less than
    `line_turn_deg` over `line_window_frac` d of track either side, at least
    `min_line_frac` d long."""
    window, min_len = cfg.line_window_frac * half_size_m, cfg.min_line_frac * half_size_m
    yaw = np.unwrap(np.arctan2(poses[:, 1, 0], poses[:, 0, 0]))
    lo = np.searchsorted(distance_m, distance_m - window)
    hi = np.minimum(np.searchsorted(distance_m, distance_m + window, side="right") - 1,
                    len(yaw) - 1)
    straight = np.abs(wrap_angle(yaw[hi] - yaw[lo])) < np.radians(cfg.line_turn_deg)
    starts = np.flatnonzero(straight & ~np.r_[False, straight[:-1]])
    ends = np.flatnonzero(straight & ~np.r_[straight[1:], False]) + 1
    line = np.full(len(poses), -1, dtype=np.int64)
    n = 0
    for s, e in zip(starts, ends):
        if distance_m[e - 1] - distance_m[s] >= min_len:
            line[s:e] = n
            n += 1
    return line


@dataclass(frozen=True)
class Consistency:
    """Consistency error of a map: per multi-line cell, the spread of the lines' depths."""

    origin: np.ndarray  # (2,) grid origin
    ny: int  # cells along y (cell id = ix * ny + iy)
    cell_m: float
    cells: np.ndarray  # (C,) ids of the cells seen by >= 2 lines
    spread: np.ndarray  # (C,) std of the lines' mean depths there (m)

    @property
    def mean_m(self) -> float:
        """The consistency error: the mean spread over the multi-line cells (NaN: none)."""
        return float(self.spread.mean()) if len(self.spread) else float("nan")

    def metrics(self) -> dict:
        """Mean and RMS spread over the multi-line cells, and how many there are."""
        empty = len(self.spread) == 0
        rms = float("nan") if empty else float(np.sqrt(np.mean(self.spread**2)))
        return {"consistency_mean_m": self.mean_m, "consistency_rms_m": rms,
                "cells_multi_line": int(len(self.cells))}

    def image(self, lo: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
        """The per-cell spread on another grid of the same cell size (NaN elsewhere)."""
        img = np.full(shape, np.nan)
        xy = self.origin + (np.column_stack([self.cells // self.ny,
                                             self.cells % self.ny]) + 0.5) * self.cell_m
        ij = np.floor((xy - lo) / self.cell_m).astype(np.int64)
        ok = np.all((ij >= 0) & (ij < shape), axis=1)
        img[ij[ok, 0], ij[ok, 1]] = self.spread[ok]
        return img


DENSE_KEYS = 4  # (cell, line) keys counted densely while there are fewer than 4 per sounding


def consistency(world: np.ndarray, ping_line: np.ndarray, offsets: np.ndarray,
                cell_m: float) -> Consistency:
    """Map consistency of soundings (N, 3) whose pings carry survey-line ids (-1: none):
    per cell and line the mean depth; per cell seen by >= 2 lines their standard deviation."""
    line = np.repeat(ping_line, np.diff(offsets))
    keep = np.flatnonzero(line >= 0)  # indices, not a copy of the kept soundings
    if len(keep) == 0:
        return Consistency(np.zeros(2), 1, cell_m, np.zeros(0, np.int64), np.zeros(0))
    line, x, y = line[keep], world[keep, 0], world[keep, 1]
    origin = np.array([x.min(), y.min()])
    ny = int(np.floor((y.max() - origin[1]) / cell_m)) + 1
    n_lines = int(line.max()) + 1
    # column by column and in place: a survey has tens of millions of soundings
    key = np.floor((x - origin[0]) / cell_m).astype(np.int64)
    key *= ny
    key += np.floor((y - origin[1]) / cell_m).astype(np.int64)
    key *= n_lines
    key += line
    del x, y, line
    z = world[keep, 2]
    if key.max() < DENSE_KEYS * len(key):  # a count per possible key: no sort of N keys
        hits = np.bincount(key)
        keys = np.flatnonzero(hits)
        mean = np.bincount(key, weights=z)[keys] / hits[keys]
    else:
        keys, inv = np.unique(key, return_inverse=True)
        mean = np.bincount(inv, weights=z) / np.bincount(inv)
    del key, z
    cells, cinv, count = np.unique(keys // n_lines, return_inverse=True, return_counts=True)
    m1 = np.bincount(cinv, weights=mean) / count
    m2 = np.bincount(cinv, weights=mean**2) / count
    spread = np.sqrt(np.maximum(m2 - m1**2, 0.0))
    multi = count >= 2
    return Consistency(origin, ny, cell_m, cells[multi], spread[multi])


def depth_grid(world: np.ndarray, origin: np.ndarray, shape: tuple[int, int],
               cell_m: float) -> np.ndarray:
    """Mean depth per cell (NaN where empty) of a fixed grid."""
    z, mask = height_grid(world, origin, cell_m, shape)
    return np.where(mask > 0, z, np.nan)


@dataclass(frozen=True)
class MapGrids:
    """The DR and the corrected map on one grid: depth (mean z) and consistency error per
    cell, NaN where empty; arrays are (nx, ny), `extent` is [x0, x1, y0, y1]."""

    extent: list[float]
    depth_before: np.ndarray
    depth_after: np.ndarray
    spread_before: np.ndarray
    spread_after: np.ndarray


def map_grids(before: np.ndarray, after: np.ndarray, c_before: Consistency,
              c_after: Consistency) -> MapGrids:
    """Both maps gridded at the consistency cell size over their common extent."""
    cell_m = c_before.cell_m
    (lo_b, hi_b), (lo_a, hi_a) = extent(before[:, :2]), extent(after[:, :2])
    lo, hi = np.minimum(lo_b, lo_a), np.maximum(hi_b, hi_a)  # per column: 10x faster
    shape = tuple(int(v) for v in np.floor((hi - lo) / cell_m) + 1)
    box = [float(lo[0]), float(lo[0] + shape[0] * cell_m), float(lo[1]),
           float(lo[1] + shape[1] * cell_m)]
    return MapGrids(extent=box, depth_before=depth_grid(before, lo, shape, cell_m),
                    depth_after=depth_grid(after, lo, shape, cell_m),
                    spread_before=c_before.image(lo, shape), spread_after=c_after.image(lo, shape))


def plot_maps(grids: MapGrids, c_before: Consistency, c_after: Consistency, path: Path, *,
              title: str) -> Path:
    """Depth image and consistency error per cell of the DR and the corrected map (2 x 2)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    extent = grids.extent
    depths = (grids.depth_before, grids.depth_after)
    vmin, vmax = np.nanpercentile(np.concatenate([g.ravel() for g in depths]), [1, 99])
    spreads = (grids.spread_before, grids.spread_after)
    smax = np.nanpercentile(spreads[0], 98) if np.isfinite(spreads[0]).any() else 1.0
    # fixed axes, not a layout engine: constrained layout took 40 % of the figure's time
    fig = plt.figure(figsize=(12, 10))
    axes = np.array([[fig.add_axes((0.07 + 0.44 * col, 0.53 - 0.47 * row, 0.36, 0.38))
                      for col in range(2)] for row in range(2)])
    for col, (name, g, sp, st) in enumerate(zip(("dead reckoning", "optimised"), depths, spreads,
                                               (c_before, c_after))):
        im = axes[0, col].imshow(g.T, origin="lower", extent=extent, cmap="viridis",
                                 vmin=vmin, vmax=vmax)
        axes[0, col].set_title(f"{name}: depth")
        im2 = axes[1, col].imshow(sp.T, origin="lower", extent=extent, cmap="magma",
                                  vmin=0, vmax=smax)
        axes[1, col].set_title(f"{name}: consistency error, mean "
                               f"{st.metrics()['consistency_mean_m']:.3f} m")
        for ax in axes[:, col]:
            ax.set_xlabel("east (m)")
            ax.set_ylabel("north (m)")
            ax.set_aspect("equal", adjustable="datalim")  # the boxes stay on their grid
    fig.colorbar(im, cax=fig.add_axes((0.9, 0.53, 0.018, 0.38)), label="z (m)")
    fig.colorbar(im2, cax=fig.add_axes((0.9, 0.06, 0.018, 0.38)), label="std of line depths (m)")
    fig.suptitle(title, y=0.97)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)
    return path


@dataclass(frozen=True)
class SoundingFields:
    """What each sounding carries into the PLY and LAZ maps: its ping, survey line (-1: in a
    turn), ping time, line file, beam number and, for the soundings the file flagged (after
    the survey's own, `placed`), why they are withheld; made once for every map of a run."""

    ping: np.ndarray  # (N + M,) uint32
    line: np.ndarray  # (N + M,) int32
    time_s: np.ndarray  # (N + M,) float64
    file: np.ndarray  # (N + M,) int32, index into the survey's meta["files"] (0: one file)
    beam: np.ndarray  # (N + M,) int32, the file's beam number (-1: not known)
    withheld: np.ndarray  # (N + M,) uint8, 0 or a code of survey.WITHHELD_REASONS

    @classmethod
    def of(cls, survey: Survey, lines: np.ndarray) -> "SoundingFields":
        w = survey.withheld
        ping = survey.ping_index() if w is None else np.r_[survey.ping_index(), w.ping]
        file = np.zeros(len(ping), np.int32) if survey.ping_file is None \
            else survey.ping_file[ping].astype(np.int32)
        beam = np.full(survey.n_soundings, -1, np.int32) if survey.beam is None else survey.beam
        reason = np.zeros(survey.n_soundings, np.uint8)
        if w is not None:
            beam, reason = np.r_[beam, w.beam].astype(np.int32), np.r_[reason, w.reason]
        return cls(ping.astype(np.uint32), lines[ping].astype(np.int32), survey.ping_time_s[ping],
                   file, beam.astype(np.int32), reason.astype(np.uint8))


def placed(survey: Survey, world: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """The map's points as `SoundingFields` lists them: the soundings (`world`), then the
    withheld ones placed with their ping's pose."""
    w = survey.withheld
    if w is None or not len(w.ping):
        return world
    held = np.einsum("nij,nj->ni", poses[w.ping, :3, :3], w.soundings) + poses[w.ping, :3, 3]
    return np.vstack([world, held])


def write_map_ply(path: Path, survey: Survey, points: np.ndarray, fields: SoundingFields) -> Path:
    """The georeferenced soundings (`placed`) as binary PLY, each with its fields; the header
    names the CRS and the origin the local coordinates are relative to."""
    e, n = survey.meta.get("origin_m", (0.0, 0.0))
    comments = (f"crs {survey.meta.get('crs') or 'none (local frame)'}",
                f"origin_m {e:.3f} {n:.3f} (add to x, y for the CRS coordinates)")
    return write_ply(path, points, comments, ping=fields.ping, line=fields.line,
                     time=fields.time_s, file=fields.file, beam=fields.beam,
                     withheld=fields.withheld)

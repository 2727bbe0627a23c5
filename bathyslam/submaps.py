"""Keyframes and their submaps (paper III-B): accumulate +-n pings, crop, de-duplicate, sample.

Pings are accumulated with the dead-reckoned poses (relative poses to the keyframe, then
back to the DR world frame, which is the same as georeferencing each ping with its own DR
pose). The crop is a square of half-size d around the keyframe, axis-aligned in the world
(default: revisits at other headings crop the same ground) or in the vehicle's heading, or
a cylinder of radius d (the paper's ablation). The +-n pings stop at the navigation's jumps
(`DeadReckoning.jumps`): soundings placed on both sides of a jump disagree by its size, and a
crop that held both would carry that error into every loop it takes part in.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bathyslam.compute import thread_map
from bathyslam.config import SubmapConfig
from bathyslam.survey import Survey


@dataclass(frozen=True)
class Keyframe:
    """One keyframe: its ping, DR pose, the sampled submap in the DR world frame and which
    soundings its full crop holds (verification registers those; kept as rows of the
    survey's flat sounding array, 4 bytes a sounding, so the crop is gathered, not made
    again)."""

    id: int
    ping: int
    pose: np.ndarray  # (4, 4) DR T_world_vehicle at the keyframe ping
    points: np.ndarray  # (n, 3) sampled cropped points, DR world frame
    crop_rows: np.ndarray  # (n_cropped,) the full crop's soundings, in its order

    @property
    def position(self) -> np.ndarray:
        return self.pose[:3, 3]

    @property
    def n_cropped(self) -> int:
        """Soundings in the full crop, before sampling."""
        return len(self.crop_rows)


def keyframe_pings(distance_m: np.ndarray, spacing_m: float) -> np.ndarray:
    """Ping indices where the travelled distance first reaches each multiple of spacing."""
    marks = np.arange(0.0, distance_m[-1] + 1e-9, spacing_m)
    return np.unique(np.searchsorted(distance_m, marks))


def crop(points: np.ndarray, pose: np.ndarray, cfg: SubmapConfig) -> np.ndarray:
    """Points (N, 3) of the DR world frame inside the keyframe's crop, without duplicates."""
    return points[crop_rows(points, pose, cfg)]


def crop_rows(points: np.ndarray, pose: np.ndarray, cfg: SubmapConfig) -> np.ndarray:
    """The rows of `points` that `crop` keeps, in its order."""
    d = cfg.crop_half_size_m
    rel = points[:, :2] - pose[:2, 3]
    if cfg.crop_frame == "vehicle":
        c, s = pose[0, 0], pose[1, 0]
        norm = np.hypot(c, s)
        rel = np.column_stack([c * rel[:, 0] + s * rel[:, 1],
                               -s * rel[:, 0] + c * rel[:, 1]]) / norm
    if cfg.crop == "cylinder":
        keep = np.einsum("ij,ij->i", rel, rel) <= d * d
    else:
        keep = (np.abs(rel[:, 0]) <= d) & (np.abs(rel[:, 1]) <= d)  # np.all(axis=1): 10x slower
    rows = np.flatnonzero(keep)
    return rows[unique_row_order(points[rows])]


def overlap_reach_m(cfg: SubmapConfig) -> float:
    """The farthest apart two keyframes can be and their crops still share ground: 2 sqrt(2) d
    for squares (corner to corner, whatever their headings), 2 d for cylinders."""
    return 2.0 * cfg.crop_half_size_m * (1.0 if cfg.crop == "cylinder" else np.sqrt(2.0))


def lexicographic_order(points: np.ndarray) -> np.ndarray:
    """np.lexsort((z, y, x)) of (N, 3) rows, 5x faster: a sort by x, then lexsort only for
    the rows whose x is tied (exact duplicates among them). That sort need not be stable
    (quicksort: 2.8x faster than a stable one): rows differing in x are ordered by x alone,
    and the tied ones are lexsorted from their index order, as np.lexsort would."""
    order = np.argsort(points[:, 0])
    x = points[order, 0]
    tied = np.flatnonzero(x[1:] == x[:-1])
    if len(tied):  # positions of tied rows: blocks of one x each, kept in place
        at = np.unique(np.r_[tied, tied + 1])
        rows = np.sort(order[at])
        order[at] = rows[np.lexsort((points[rows, 2], points[rows, 1], points[rows, 0]))]
    return order


def unique_rows(points: np.ndarray) -> np.ndarray:
    """Rows of (N, 3) without exact duplicates, in lexicographic order (x, then y, then z)."""
    return points[unique_row_order(points)]


def unique_row_order(points: np.ndarray) -> np.ndarray:
    """The rows `unique_rows` keeps, in its order (of tied rows, the first in sort order)."""
    if len(points) < 2:
        return np.arange(len(points))
    order = lexicographic_order(points)
    p = points[order]
    keep = np.empty(len(p), dtype=bool)
    keep[0] = True
    keep[1:] = (p[1:, 0] != p[:-1, 0]) | (p[1:, 1] != p[:-1, 1]) | (p[1:, 2] != p[:-1, 2])
    return order[keep]


def ping_window(ping: int, n: int, n_pings: int, breaks: np.ndarray = ()) -> tuple[int, int]:
    """Pings lo..hi-1: the +-n around `ping`, stopping at the `breaks` (sorted steps k: the
    track jumps between ping k and k + 1)."""
    lo, hi = max(ping - n, 0), min(ping + n + 1, n_pings)
    k = int(np.searchsorted(breaks, ping))  # breaks[k - 1] < ping <= breaks[k]
    if k > 0:
        lo = max(lo, int(breaks[k - 1]) + 1)
    if k < len(breaks):
        hi = min(hi, int(breaks[k]) + 1)
    return lo, hi


def ping_boxes(world: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """(P, 4): each ping's horizontal bounding box, x min, y min, x max, y max (an empty
    ping's is inf, inf, -inf, -inf: it meets nothing)."""
    counts = np.diff(offsets)
    boxes = np.tile([np.inf, np.inf, -np.inf, -np.inf], (len(counts), 1))
    some = counts > 0
    if some.any():
        starts = offsets[:-1][some]
        for c in (0, 1):
            boxes[some, c] = np.minimum.reduceat(world[:, c], starts)
            boxes[some, c + 2] = np.maximum.reduceat(world[:, c], starts)
    return boxes


def full_crop(world: np.ndarray, offsets: np.ndarray, ping: int, pose: np.ndarray,
              cfg: SubmapConfig, *, breaks: np.ndarray = (),
              boxes: np.ndarray | None = None) -> np.ndarray:
    """The keyframe's whole crop (before sampling): the +-n pings around `ping` (not past a
    break, see `ping_window`), cropped. With the pings' `boxes` (`ping_boxes`) only the
    pings whose box meets the crop's are looked at: a straight line crosses a crop in a
    fifth of its +-250 pings."""
    return world[full_crop_rows(world, offsets, ping, pose, cfg, breaks=breaks, boxes=boxes)]


def full_crop_rows(world: np.ndarray, offsets: np.ndarray, ping: int, pose: np.ndarray,
                   cfg: SubmapConfig, *, breaks: np.ndarray = (),
                   boxes: np.ndarray | None = None) -> np.ndarray:
    """The rows of `world` that `full_crop` holds, in its order."""
    lo, hi = ping_window(ping, cfg.half_window_pings, len(offsets) - 1, breaks)
    if boxes is None:
        return offsets[lo] + crop_rows(world[offsets[lo]:offsets[hi]], pose, cfg)
    reach = cfg.crop_half_size_m  # the crop's box: a square or a cylinder in the world frame,
    if cfg.crop != "cylinder" and cfg.crop_frame == "vehicle":  # a turned square otherwise
        c, s = pose[0, 0], pose[1, 0]
        reach *= (abs(c) + abs(s)) / np.hypot(c, s)
    (x, y), b = pose[:2, 3], boxes[lo:hi]
    meet = lo + np.flatnonzero((b[:, 0] <= x + reach) & (b[:, 2] >= x - reach)
                               & (b[:, 1] <= y + reach) & (b[:, 3] >= y - reach))
    runs = np.split(meet, np.flatnonzero(np.diff(meet) > 1) + 1) if len(meet) else []
    if len(runs) == 1:
        first = offsets[runs[0][0]]
        return first + crop_rows(world[first:offsets[runs[0][-1] + 1]], pose, cfg)
    rows = np.concatenate([np.arange(offsets[r[0]], offsets[r[-1] + 1]) for r in runs]
                          or [np.zeros(0, dtype=np.int64)])
    return rows[crop_rows(world[rows], pose, cfg)]


def build_keyframes(survey: Survey, poses: np.ndarray, distance_m: np.ndarray,
                    cfg: SubmapConfig, seed: int, *, world: np.ndarray | None = None,
                    breaks: np.ndarray = (), threads: int = 1) -> tuple[list[Keyframe], int]:
    """Keyframes with sampled submaps from DR poses; returns (keyframes, skipped count).
    `world` is the soundings georeferenced with `poses`, when the caller has them; no
    submap spans a step in `breaks` (the navigation's jumps). Keyframes are cropped on
    `threads` threads (numpy's sorts and gathers release the GIL), each from its own seed,
    so the keyframes do not depend on the thread count."""
    world = survey.world_soundings(poses) if world is None else world
    boxes = ping_boxes(world, survey.ping_offsets)
    small = np.int32 if len(world) <= np.iinfo(np.int32).max else np.int64

    def submap(ping: int) -> tuple[np.ndarray, np.ndarray] | None:
        """The keyframe's crop rows and sampled points (None: too few soundings)."""
        rows = full_crop_rows(world, survey.ping_offsets, ping, poses[ping], cfg,
                              breaks=breaks, boxes=boxes)
        if len(rows) < cfg.min_points:
            return None
        sample = rows
        if len(rows) > cfg.n_points:
            rng = np.random.default_rng([seed, ping])
            sample = rows[np.sort(rng.choice(len(rows), cfg.n_points, replace=False))]
        return rows.astype(small), world[sample]

    pings = [int(p) for p in keyframe_pings(distance_m, cfg.keyframe_spacing_m)]
    made = thread_map(submap, pings, threads)
    kept = [(ping, m) for ping, m in zip(pings, made) if m is not None]
    keyframes = [Keyframe(id=n, ping=ping, pose=poses[ping].copy(), points=points, crop_rows=rows)
                 for n, (ping, (rows, points)) in enumerate(kept)]
    return keyframes, len(pings) - len(kept)

"""Scan Context (Kim and Kim, IROS 2018) on keyframe crops, as a loop-detection baseline.

A polar grid around the keyframe (N_r rings x N_s sectors out to L_max) holding the maximum
height of the points in each bin, heights taken above the crop's minimum; two descriptors
are compared by the column-shift cosine distance, the minimum over all N_s shifts of the
mean (1 - cosine) over the columns both have. The paper's 20 x 60 bins and L_max = 80 m
(for 3-D LiDAR) are kept, with L_max rescaled to the crop half-size d. Score = 1 - distance.
"""

from __future__ import annotations

import numpy as np

N_RINGS, N_SECTORS = 20, 60


def scan_context(points: np.ndarray, centre: np.ndarray, max_range_m: float) -> np.ndarray:
    """(N_RINGS, N_SECTORS) max height above the crop minimum per polar bin (0 = empty)."""
    rel = points[:, :2] - centre[:2]
    r = np.hypot(rel[:, 0], rel[:, 1])
    keep = r < max_range_m
    theta = np.arctan2(rel[keep, 1], rel[keep, 0]) + np.pi
    ring = np.minimum((r[keep] / max_range_m * N_RINGS).astype(np.int64), N_RINGS - 1)
    sector = np.minimum((theta / (2 * np.pi) * N_SECTORS).astype(np.int64), N_SECTORS - 1)
    height = points[keep, 2] - points[:, 2].min()
    desc = np.zeros(N_RINGS * N_SECTORS)
    np.maximum.at(desc, ring * N_SECTORS + sector, height)
    return desc.reshape(N_RINGS, N_SECTORS)


def scan_context_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Minimum over column shifts of b of the mean cosine distance of non-empty columns."""
    shifts = np.stack([np.roll(b, s, axis=1) for s in range(b.shape[1])])  # (S, R, N)
    na = np.linalg.norm(a, axis=0)  # (N,)
    nb = np.linalg.norm(shifts, axis=1)  # (S, N)
    dot = np.einsum("rn,srn->sn", a, shifts)
    valid = (na > 0) & (nb > 0)
    cos = np.where(valid, dot / np.where(valid, na * nb, 1.0), 0.0)
    count = valid.sum(axis=1)
    dist = np.where(count > 0, (valid - cos).sum(axis=1) / np.maximum(count, 1), 1.0)
    return float(dist.min())


class ScanContext:
    """Baseline interface: keyframe crops in, one score per candidate pair out."""

    name = "Scan Context"
    requires = None  # numpy only

    def __init__(self, half_size_m: float) -> None:
        self.max_range_m = half_size_m

    def score_pairs(self, keyframes: list, pairs: np.ndarray) -> np.ndarray:
        desc = {k: scan_context(keyframes[k].points, keyframes[k].position, self.max_range_m)
                for k in np.unique(pairs)}
        return np.array([1.0 - scan_context_distance(desc[int(j)], desc[int(i)]) for i, j in pairs])

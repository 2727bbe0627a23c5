"""Similarity of two feature-mapped clouds (paper III-D): per-map S and their sum Gamma.

Point similarity s(a, b) = 1 - |a - b| / (max(|a|, |b|) + eps). Two pairings:
- `nearest` (the authors' code): every point of B is paired with its nearest point of A in
  a common frame (the DR world frame), S_BA = mean s over B, likewise S_AB, S = min of both.
  Two searches for the nearest point (`PcssConfig.nearest_search`, `pcss.nearest`):
  `exact`, the 3-D nearest from plan buckets (the pairs of the authors' KD-tree), and
  `grid`, the nearest in plan read from a grid per cloud (exact where depth decides). The
  crops are 2.5-D, so the two mostly agree, and a lookup needs no search: 3-4x faster;
- `all_pairs` (the paper's Eq. (10)): S = mean of s over all |A| x |B| pairs, independent of
  any pose. Exact in O(n log n): for a, b of the same sign s = (m + eps) / (M + eps), for
  opposite signs s = (eps - m) / (M + eps), with m, M the smaller and larger of |a|, |b|;
  so with each map split by sign and sorted, running sums of x and 1/(x + eps) give the mean.
Gamma = sum of the six S (0..6); a loop if Gamma > gamma.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from bathyslam.pcss.features import MAP_NAMES, FeatureMaps
from bathyslam.pcss.nearest import NearestIndex, TreeNearest, nearest_index

EPS = 2.220446049250313e-16


@dataclass(frozen=True)
class Similarity:
    """Gamma and the six per-map similarities S (in MAP_NAMES order)."""

    gamma: float
    S: np.ndarray  # (6,)

    def __getitem__(self, name: str) -> float:
        return float(self.S[MAP_NAMES.index(name)])


def point_similarity(a: np.ndarray, b: np.ndarray, eps: float = EPS) -> np.ndarray:
    """Elementwise s(a, b) = 1 - |a - b| / (max(|a|, |b|) + eps)."""
    return 1.0 - np.abs(a - b) / (np.maximum(np.abs(a), np.abs(b)) + eps)


def nearest_similarity(fa: FeatureMaps, fb: FeatureMaps, index_a: NearestIndex | None = None,
                       index_b: NearestIndex | None = None, eps: float = EPS, *,
                       b_to_a: np.ndarray | None = None) -> np.ndarray:
    """Per-map S with nearest-neighbour pairing, (6,): the clouds in a common frame, or
    with `b_to_a` (4x4), B's points moved by it into A's frame (each index stays in its
    cloud's frame, so it serves whatever frame the pair is compared in). Without indices,
    exact 3-D nearest neighbours."""
    a_to_b = None if b_to_a is None else np.linalg.inv(b_to_a)
    id_ba = (index_a or TreeNearest(fa.points)).nearest(fb.points, b_to_a)
    id_ab = (index_b or TreeNearest(fb.points)).nearest(fa.points, a_to_b)
    return np.minimum(_mean_similarity(fa.maps, fb.maps, id_ab, eps),
                      _mean_similarity(fb.maps, fa.maps, id_ba, eps))


def _mean_similarity(maps: np.ndarray, other: np.ndarray, partner: np.ndarray,
                     eps: float) -> np.ndarray:
    """Mean s of each map's points with their partners' (6,): `_similarity_sums` over the
    points, 10x faster than numpy's take and elementwise passes over (8192, 6) maps."""
    sums = _similarity_sums(np.ascontiguousarray(maps, dtype=np.float64),
                            np.ascontiguousarray(other, dtype=np.float64),
                            np.asarray(partner, dtype=np.int64), float(eps))
    return sums / len(maps)


@numba.njit(cache=True, nogil=True)
def _similarity_sums(maps, other, partner, eps):
    """Per map, the sum over points of s(point, its partner)."""
    sums = np.zeros(maps.shape[1])
    for t in range(maps.shape[0]):
        p = partner[t]
        for k in range(maps.shape[1]):
            a, b = maps[t, k], other[p, k]
            sums[k] += 1.0 - abs(a - b) / (max(abs(a), abs(b)) + eps)
    return sums


@dataclass(frozen=True)
class SortedMap:
    """One feature map split by sign (non-negative, negative): per part the sorted absolute
    values v, 1 / (v + eps), prefix sums of v and suffix sums of 1 / (v + eps)."""

    values: tuple
    inverse: tuple
    prefix: tuple  # cumulative sums of v, with a leading 0
    suffix: tuple  # sums of 1/(v + eps) from each index to the end, with a trailing 0
    ranks: tuple  # 0, 1, ..., len(v) - 1 as floats (for `_count_below`)
    n: int


def sort_map(x: np.ndarray, eps: float = EPS) -> SortedMap:
    """Precompute what `all_pairs_mean` needs from one cloud's map (done once per keyframe).

    Suffix (not prefix) sums for 1/(v + eps): near-zero v give huge terms, which a
    prefix-sum difference would cancel catastrophically."""
    parts = [np.sort(part) for part in (x[x >= 0], -x[x < 0])]
    inverse = [1.0 / (v + eps) for v in parts]
    return SortedMap(
        values=tuple(parts), inverse=tuple(inverse),
        prefix=tuple(np.concatenate([[0.0], np.cumsum(v)]) for v in parts),
        suffix=tuple(np.concatenate([np.cumsum(w[::-1])[::-1], [0.0]]) for w in inverse),
        ranks=tuple(np.arange(len(v), dtype=np.float64) for v in parts), n=len(x))


def _count_below(v: np.ndarray, u: np.ndarray, ranks: np.ndarray) -> np.ndarray:
    """#(v < u) for every u (both sorted): np.interp walks sorted queries with a guess,
    about twice as fast as searchsorted. Where u equals some v the count may differ by the
    tied entries, which changes nothing: at |a| = |b| both branches of s agree."""
    return np.floor(np.interp(u, v, ranks, left=-1.0, right=len(v) - 1.0)).astype(np.int64) + 1


def all_pairs_mean(a: SortedMap, b: SortedMap, eps: float = EPS) -> float:
    """Exact mean of s(a_i, b_j) over all pairs, from two `sort_map` results.

    For |a| = u and the |b| values v (sorted), with k = #(v < u): pairs with v >= u
    contribute (+-u + eps) / (v + eps) and pairs with v < u contribute (+-v + eps) / (u + eps),
    + for equal signs and - for opposite ones."""
    total = 0.0
    for sa in (0, 1):
        u, inv_u = a.values[sa], a.inverse[sa]
        if not len(u):
            continue
        for sb in (0, 1):
            v = b.values[sb]
            if not len(v):
                continue
            k = _count_below(v, u, b.ranks[sb])
            high, low = b.suffix[sb][k], b.prefix[sb][k]
            sign = 1.0 if sa == sb else -1.0
            total += (sign * np.dot(u, high) + eps * high.sum()
                      + np.dot(sign * low + eps * k, inv_u))
    return total / (a.n * b.n)


def all_pairs_similarity(sorted_a: list[SortedMap], sorted_b: list[SortedMap],
                         eps: float = EPS) -> np.ndarray:
    """Per-map S with the paper's all-pairs mean, (6,)."""
    return np.array([all_pairs_mean(a, b, eps) for a, b in zip(sorted_a, sorted_b)])


def similarity(cloud_a: np.ndarray, cloud_b: np.ndarray, config=None) -> Similarity:
    """Gamma and per-map S of two (N, 3) clouds in a common frame.

    `config` is a `bathyslam.config.PcssConfig` (defaults: the paper's settings, M = 100,
    surface variation, nearest pairing).
    """
    from bathyslam.config import PcssConfig
    from bathyslam.pcss.features import feature_maps

    cfg = config or PcssConfig()
    fa, fb = feature_maps(cloud_a, cfg), feature_maps(cloud_b, cfg)
    if cfg.pairing == "nearest":
        S = nearest_similarity(fa, fb, nearest_index(fa.points, cfg.nearest_search),
                               nearest_index(fb.points, cfg.nearest_search), cfg.epsilon)
    else:
        S = all_pairs_similarity([sort_map(c, cfg.epsilon) for c in fa.maps.T],
                                 [sort_map(c, cfg.epsilon) for c in fb.maps.T], cfg.epsilon)
    return Similarity(gamma=float(S.sum()), S=S)

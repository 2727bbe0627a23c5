"""Similarity of two feature-mapped clouds (paper III-D): per-map S and their sum Gamma.

Point similarity s(a, b) = 1 - |a - b| / (max(|a|, |b|) + eps). Two pairings:
- `nearest` (the authors' code): every point of B is paired with its nearest point of A in
  a common frame (the DR world frame), S_BA = mean s over B, likewise S_AB, S = min of both.
  The exact nearest neighbours come from pykdtree: the same pairs as scipy's cKDTree (200 of
  200 real pairs gave bit-identical S), its trees build 4.6x and its queries 1.7x faster;
- `all_pairs` (the paper's Eq. (10)): S = mean of s over all |A| x |B| pairs, independent of
  any pose. Exact in O(n log n): for a, b of the same sign s = (m + eps) / (M + eps), for
  opposite signs s = (eps - m) / (M + eps), with m, M the smaller and larger of |a|, |b|;
  so with each map split by sign and sorted, running sums of x and 1/(x + eps) give the mean.
Gamma = sum of the six S (0..6); a loop if Gamma > gamma.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache

import numpy as np
from pykdtree.kdtree import KDTree
from threadpoolctl import ThreadpoolController

from bathyslam.pcss.features import MAP_NAMES, FeatureMaps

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


@cache
def _openmp() -> ThreadpoolController:
    """pykdtree's OpenMP runtime. Its queries run on one thread: the workers already fill the
    cores, and a process that ran an OpenMP team and then forks gets workers that hang in
    their first query (GNU libgomp; measured with a process pool)."""
    return ThreadpoolController().select(user_api="openmp")


def nearest_ids(tree: KDTree, points: np.ndarray) -> np.ndarray:
    """Index of each point's nearest point in `tree` (exact), on one thread."""
    with _openmp().limit(limits=1):
        return tree.query(points, k=1)[1]


def nearest_similarity(fa: FeatureMaps, fb: FeatureMaps, tree_a: KDTree | None = None,
                       tree_b: KDTree | None = None, eps: float = EPS) -> np.ndarray:
    """Per-map S with nearest-neighbour pairing in the clouds' common frame, (6,); the trees
    are pykdtree's over each cloud's points (C-contiguous float64)."""
    pa, pb = (np.ascontiguousarray(f.points, dtype=np.float64) for f in (fa, fb))
    id_ba = nearest_ids(KDTree(pa) if tree_a is None else tree_a, pb)
    id_ab = nearest_ids(KDTree(pb) if tree_b is None else tree_b, pa)
    s_ba = point_similarity(fb.maps, fa.maps[id_ba], eps).mean(axis=0)
    s_ab = point_similarity(fa.maps, fb.maps[id_ab], eps).mean(axis=0)
    return np.minimum(s_ab, s_ba)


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
        S = nearest_similarity(fa, fb, eps=cfg.epsilon)
    else:
        S = all_pairs_similarity([sort_map(c, cfg.epsilon) for c in fa.maps.T],
                                 [sort_map(c, cfg.epsilon) for c in fb.maps.T], cfg.epsilon)
    return Similarity(gamma=float(S.sum()), S=S)

"""Similarity of two feature-mapped clouds (paper III-D): per-map S and their sum Gamma.

Point similarity s(a, b) = 1 - |a - b| / (max(|a|, |b|) + eps). Two pairings:
- `nearest` (the authors' code): every point of B is paired with its nearest point of A in
  a common frame (the DR world frame), S_BA = mean s over B, likewise S_AB, S = min of both.
  Two searches for the nearest point (`PcssConfig.nearest_search`): `exact`, the 3-D
  nearest from pykdtree (the same pairs as scipy's cKDTree, 200 of 200 real pairs gave
  bit-identical S; its trees build 4.6x and its queries 1.7x faster), and `grid`, the
  nearest in plan read from a grid per cloud (`PlanGrid`, exact where depth decides). The
  crops are 2.5-D, so the two mostly agree, and a lookup needs no search: 5x faster a pair;
- `all_pairs` (the paper's Eq. (10)): S = mean of s over all |A| x |B| pairs, independent of
  any pose. Exact in O(n log n): for a, b of the same sign s = (m + eps) / (M + eps), for
  opposite signs s = (eps - m) / (M + eps), with m, M the smaller and larger of |a|, |b|;
  so with each map split by sign and sorted, running sums of x and 1/(x + eps) give the mean.
Gamma = sum of the six S (0..6); a loop if Gamma > gamma.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache
from typing import Protocol

import numpy as np
from pykdtree.kdtree import KDTree
from scipy import ndimage
from threadpoolctl import ThreadpoolController

from bathyslam.geometry import extent, transform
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


class NearestIndex(Protocol):
    """A cloud's index for the `nearest` pairing: `nearest(points, pose)` gives, for each of
    (m, 3) points moved by `pose` (4x4, None: as they are), the index of its partner in the
    cloud."""

    def nearest(self, points: np.ndarray, pose: np.ndarray | None = None) -> np.ndarray: ...


class ExactNearest:
    """The exact 3-D nearest point: pykdtree's KD-tree, queried on one thread."""

    def __init__(self, points: np.ndarray) -> None:
        self._tree = KDTree(np.ascontiguousarray(points, dtype=np.float64))

    def nearest(self, points: np.ndarray, pose: np.ndarray | None = None) -> np.ndarray:
        moved = points if pose is None else transform(pose, points)
        with _openmp().limit(limits=1):
            return self._tree.query(np.ascontiguousarray(moved, dtype=np.float64), k=1)[1]


@dataclass(frozen=True)
class PlanCells:
    """A `PlanGrid` without its cloud: square cells of `cell` m from `origin`, each naming
    the point it holds. Built once per keyframe, in the task that makes its feature maps, and
    carried with them (64 kB for 8192 points), instead of once in every worker scoring it."""

    origin: np.ndarray  # (2,) the corner of cell (0, 0)
    cell: float
    spacing: float  # the cloud's mean point spacing over its xy box
    shape: tuple[int, int]
    ids: np.ndarray  # (rows * cols,) int16 (int32 past 32,767 points): each cell's point

    @classmethod
    def of(cls, points: np.ndarray, cell_frac: float = 0.5, margin: int = 2) -> "PlanCells":
        """Cells of `cell_frac` times the mean point spacing over the cloud's xy box, plus
        `margin` cells; each holds the point nearest its centre, an empty cell its nearest
        filled cell's point (scipy's Euclidean distance transform)."""
        xy = np.asarray(points, dtype=np.float64)[:, :2]
        lo, hi = extent(xy)
        spacing = max(np.sqrt(np.prod(np.maximum(hi - lo, 1e-9)) / len(xy)), 1e-6)
        cell = cell_frac * spacing
        origin = lo - margin * cell
        shape = tuple(int(v) for v in np.floor((hi - origin) / cell) + margin + 1)
        ij = np.floor((xy - origin) / cell).astype(np.int64)
        flat = ij[:, 0] * shape[1] + ij[:, 1]
        off = xy - (origin + (ij + 0.5) * cell)
        # by cell, then by distance to the cell's centre (< 0.5 of a cell squared)
        order = np.argsort(flat + (off[:, 0] ** 2 + off[:, 1] ** 2) / cell ** 2, kind="stable")
        first = np.r_[True, flat[order[1:]] != flat[order[:-1]]]
        small = np.int16 if len(xy) <= np.iinfo(np.int16).max else np.int32
        ids = np.full(shape, -1, dtype=small)  # 4 cells a point: int64 quadruples a block
        ids.flat[flat[order[first]]] = order[first]
        ii, jj = ndimage.distance_transform_edt(ids < 0, return_distances=False,
                                                return_indices=True)
        return cls(origin=origin, cell=cell, spacing=spacing, shape=shape,
                   ids=ids.ravel()[ii.ravel() * shape[1] + jj.ravel()])


class PlanGrid:
    """The nearest point in plan, read from a cloud's `PlanCells` (built here unless given),
    and the exact 3-D nearest where depth decides. A query outside the grid reads the
    border cell below it (`plan_nearest`: within the grid at most 2 sqrt(2) cells further in
    plan than the exact nearest, tested). Where the partner read lies further off in depth
    than in plan and than the point spacing (crops at different depths: there the 3-D
    nearest is another point), `nearest` asks an exact KD-tree instead."""

    def __init__(self, points: np.ndarray, cells: PlanCells | None = None) -> None:
        self.points = np.ascontiguousarray(points, dtype=np.float64)
        layout = cells or PlanCells.of(self.points)
        self.origin, self.cell, self.shape = layout.origin, layout.cell, layout.shape
        self.spacing, self.ids = layout.spacing, layout.ids
        self._exact: ExactNearest | None = None  # built the first time depth decides

    def cells(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Row and column of each point's cell, clipped to the grid."""
        i = np.floor((points[:, 0] - self.origin[0]) / self.cell).astype(np.int64)
        j = np.floor((points[:, 1] - self.origin[1]) / self.cell).astype(np.int64)
        return np.clip(i, 0, self.shape[0] - 1), np.clip(j, 0, self.shape[1] - 1)

    def plan_nearest(self, points: np.ndarray) -> np.ndarray:
        """The grid's partner of each point, by plan alone."""
        i, j = self.cells(points)
        return self.ids[i * self.shape[1] + j]

    def nearest(self, points: np.ndarray, pose: np.ndarray | None = None) -> np.ndarray:
        moved = points if pose is None else transform(pose, points)
        ids = self.plan_nearest(moved)
        gap = moved - np.take(self.points, ids, axis=0)
        deep = gap[:, 2] ** 2 > np.maximum(gap[:, 0] ** 2 + gap[:, 1] ** 2, self.spacing ** 2)
        if deep.any():
            if self._exact is None:
                self._exact = ExactNearest(self.points)
            ids = ids.astype(np.int64)
            ids[deep] = self._exact.nearest(moved[deep])
        return ids


def nearest_index(points: np.ndarray, search: str = "grid", cells: PlanCells | None = None
                  ) -> NearestIndex:
    """The `nearest` pairing's index of a cloud for `PcssConfig.nearest_search` (the grid
    from the cloud's `cells` where given)."""
    if search == "grid":
        return PlanGrid(points, cells)
    if search == "exact":
        return ExactNearest(points)
    raise ValueError(f"unknown nearest search {search!r}")


def nearest_similarity(fa: FeatureMaps, fb: FeatureMaps, index_a: NearestIndex | None = None,
                       index_b: NearestIndex | None = None, eps: float = EPS, *,
                       b_to_a: np.ndarray | None = None) -> np.ndarray:
    """Per-map S with nearest-neighbour pairing, (6,): the clouds in a common frame, or
    with `b_to_a` (4x4), B's points moved by it into A's frame (each index stays in its
    cloud's frame, so it serves whatever frame the pair is compared in). Without indices,
    exact 3-D nearest neighbours."""
    a_to_b = None if b_to_a is None else np.linalg.inv(b_to_a)
    id_ba = (index_a or ExactNearest(fa.points)).nearest(fb.points, b_to_a)
    id_ab = (index_b or ExactNearest(fb.points)).nearest(fa.points, a_to_b)
    return np.minimum(_mean_similarity(fa.maps, fb.maps, id_ab, eps),
                      _mean_similarity(fb.maps, fa.maps, id_ba, eps))


def _mean_similarity(maps: np.ndarray, other: np.ndarray, partner: np.ndarray,
                     eps: float) -> np.ndarray:
    """Mean s of each map's points with their partners' (6,). np.take and einsum: 3x and 3.5x
    faster than fancy indexing and .mean(axis=0) on (8192, 6) maps."""
    s = point_similarity(maps, np.take(other, partner, axis=0), eps)
    return np.einsum("ij->j", s) / len(s)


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

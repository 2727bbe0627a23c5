"""The `nearest` pairing's searches: each point's partner in the other cloud (numba).

- `BucketNearest` (`exact`): the exact 3-D nearest point. A crop is a swath: bucketed by
  plan cell (`NearestCells`), a query's nearest point lies near it in plan. Each query
  starts from a point known to be near (its predecessor's partner, the queries being a
  survey's soundings in order, or a point of the nearest filled cell) and scans every point
  within that distance in plan: the rows of cells that the disc crosses, each a contiguous
  run of the cloud in cell order, the disc shrinking as nearer points turn up. A point left
  out is further in plan than the best found, and its 3-D distance is never less, so the
  result is the exact nearest; ties go to the lower index (a brute-force argmin's). A query
  whose first bound reaches more than `REACH` cells past its plan distance to the cloud's
  box (a crop far off in depth) asks the KD-tree (`TreeNearest`) instead: exact too, and
  where it ties among duplicates of one position it picks a point with the same features
  (its M neighbours are the duplicate's, ties broken by index), so S does not change.
- `PlanGrid` (`grid`): the nearest in plan read from a grid of half the point spacing
  (`PlanCells`), and the exact 3-D nearest where depth decides.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache
from typing import Protocol

import numba
import numpy as np
from pykdtree.kdtree import KDTree
from scipy import ndimage
from threadpoolctl import ThreadpoolController

from bathyslam.geometry import extent, transform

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


class TreeNearest:
    """The exact 3-D nearest point: pykdtree's KD-tree, queried on one thread (the same pairs
    as scipy's cKDTree; its trees build 4.6x and its queries 1.7x faster)."""

    def __init__(self, points: np.ndarray) -> None:
        self._tree = KDTree(np.ascontiguousarray(points, dtype=np.float64))

    def nearest(self, points: np.ndarray, pose: np.ndarray | None = None) -> np.ndarray:
        moved = points if pose is None else transform(pose, points)
        with _openmp().limit(limits=1):
            return self._tree.query(np.ascontiguousarray(moved, dtype=np.float64), k=1)[1]


class CompiledNearest:
    """A compiled search over a cloud's `points` (`_search` writes each query's partner,
    -1 where it leaves the query to the tree) and pykdtree's KD-tree for those, built on
    first need."""

    points: np.ndarray
    _tree: TreeNearest | None = None

    def _search(self, queries: np.ndarray, out: np.ndarray) -> int:
        """Partners of (m, 3) contiguous `queries` into `out`; how many are left (-1)."""
        raise NotImplementedError

    def nearest(self, points: np.ndarray, pose: np.ndarray | None = None) -> np.ndarray:
        moved = np.ascontiguousarray(points if pose is None else transform(pose, points),
                                     dtype=np.float64)
        ids = np.empty(len(moved), dtype=np.int64)
        if self._search(moved, ids):
            if self._tree is None:
                self._tree = TreeNearest(self.points)
            left = ids < 0
            ids[left] = self._tree.nearest(moved[left])
        return ids


# points a cell holds on a flat cloud of the mean plan density (1 to 32 measured on 300 of
# the demo's scored pairs, 2 to 8 within 5 % there, and on track neighbours, 2 the fastest)
CELL_POINTS = 2.0
# a first bound reaching this many cells past the plan distance to the grid's box (a crop
# far off in depth) goes to the KD-tree: a tree query is cheaper there
REACH = 8


@dataclass(frozen=True)
class NearestCells:
    """A cloud's point indices by plan cell: square cells of `cell` m from `origin`,
    `shape` cells; cell c holds `order[starts[c]:starts[c + 1]]` (by index), and `near[c]`
    is the position in `order` of a point of the filled cell nearest c. Built once per
    keyframe with its feature maps and carried with them (about 65 kB for 8,192 points)."""

    origin: np.ndarray  # (2,)
    cell: float
    shape: tuple[int, int]
    order: np.ndarray  # (n,) int32
    starts: np.ndarray  # (cells + 1,) int32
    near: np.ndarray  # (cells,) int32

    @classmethod
    def of(cls, points: np.ndarray) -> "NearestCells":
        """Cells holding `CELL_POINTS` points each on the cloud's mean plan density (at most
        4,096 a side)."""
        xy = np.asarray(points, dtype=np.float64)[:, :2]
        lo, hi = extent(xy)
        area = float(np.prod(np.maximum(hi - lo, 1e-6)))
        cell = max(np.sqrt(CELL_POINTS * area / len(xy)), float(np.max(hi - lo)) / 4096, 1e-6)
        shape = tuple(int(v) for v in np.floor((hi - lo) / cell) + 1)
        ij = np.minimum(np.floor((xy - lo) / cell).astype(np.int64), np.array(shape) - 1)
        flat = ij[:, 0] * shape[1] + ij[:, 1]
        order = np.argsort(flat, kind="stable")
        starts = np.searchsorted(flat[order], np.arange(shape[0] * shape[1] + 1))
        empty = (np.diff(starts) == 0).reshape(shape)
        filled = np.arange(empty.size)
        if empty.any():
            ii, jj = ndimage.distance_transform_edt(empty, return_distances=False,
                                                    return_indices=True)
            filled = (ii * shape[1] + jj).ravel()
        return cls(origin=lo, cell=cell, shape=shape, order=order.astype(np.int32),
                   starts=starts.astype(np.int32), near=starts[filled].astype(np.int32))

    @property
    def grid(self) -> tuple:
        return (float(self.origin[0]), float(self.origin[1]), float(self.cell),
                self.shape[0], self.shape[1])


class BucketNearest(CompiledNearest):
    """The exact 3-D nearest point of a cloud, from its `NearestCells` (built here unless
    given) and its points in cell order (a copy, 196 kB for 8,192 points, made where the
    index is); queries too far from the cloud go to the KD-tree."""

    def __init__(self, points: np.ndarray, cells: NearestCells | None = None) -> None:
        self.points = np.ascontiguousarray(points, dtype=np.float64)
        self.cells = cells or NearestCells.of(self.points)
        self._xyz = np.ascontiguousarray(self.points[self.cells.order].T)  # (3, n)

    def _search(self, queries: np.ndarray, out: np.ndarray) -> int:
        c = self.cells
        return _nearest(queries, c.grid, c.order, c.starts, c.near, *self._xyz, REACH, out)


@numba.njit(cache=True, nogil=True)
def _nearest(queries, grid, order, starts, near, xs, ys, zs, reach, out):
    """Each query's nearest point (index into the cloud), -1 where the first bound reaches
    more than `reach` cells past the plan distance to the grid's box; returns how many."""
    ox, oy, h, nx, ny = grid
    ex, ey = ox + nx * h, oy + ny * h  # the grid's far corner
    unsettled = 0
    last = -1  # the last query's partner, a position in cell order
    for t in range(queries.shape[0]):
        qx, qy, qz = queries[t, 0], queries[t, 1], queries[t, 2]
        ci = min(max(int(np.floor((qx - ox) / h)), 0), nx - 1)
        cj = min(max(int(np.floor((qy - oy) / h)), 0), ny - 1)
        best_s = near[ci * ny + cj]
        best = (xs[best_s] - qx) ** 2 + (ys[best_s] - qy) ** 2 + (zs[best_s] - qz) ** 2
        if last >= 0:
            d = (xs[last] - qx) ** 2 + (ys[last] - qy) ** 2 + (zs[last] - qz) ** 2
            if d < best:
                best, best_s = d, last
        out_x = max(ox - qx, 0.0, qx - ex)  # plan distance to the grid's box, by axis
        out_y = max(oy - qy, 0.0, qy - ey)
        if np.sqrt(best) - np.sqrt(out_x * out_x + out_y * out_y) > reach * h:
            out[t] = -1
            unsettled += 1
            last = -1
            continue
        span = np.sqrt(max(best - out_y * out_y, 0.0))
        i_lo = max(int(np.floor((qx - span - ox) / h)), 0)
        i_hi = min(int(np.floor((qx + span - ox) / h)), nx - 1)
        for way in range(2):  # rows from the query's outwards, down then up
            i = ci if way == 0 else ci + 1
            while i_lo <= i <= i_hi:
                gx = max(ox + i * h - qx, 0.0, qx - ox - (i + 1) * h)
                if gx * gx > best:
                    break  # and every row beyond
                half = np.sqrt(best - gx * gx)
                j0 = max(int(np.floor((qy - half - oy) / h)), 0)
                j1 = min(int(np.floor((qy + half - oy) / h)), ny - 1)
                if j0 <= j1:
                    a, b = starts[i * ny + j0], starts[i * ny + j1 + 1]
                    low = np.inf  # the run's least distance first (a vectorised pass) ...
                    for s in range(a, b):
                        low = min(low, (xs[s] - qx) ** 2 + (ys[s] - qy) ** 2 + (zs[s] - qz) ** 2)
                    if low <= best:  # ... and where it is as near, which point
                        for s in range(a, b):
                            d = (xs[s] - qx) ** 2 + (ys[s] - qy) ** 2 + (zs[s] - qz) ** 2
                            if d < best or (d == best and order[s] < order[best_s]):
                                best, best_s = d, s
                i += -1 if way == 0 else 1
        out[t] = order[best_s]
        last = best_s
    return unsettled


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


class PlanGrid(CompiledNearest):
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

    def cells(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Row and column of each point's cell, clipped to the grid."""
        i = np.floor((points[:, 0] - self.origin[0]) / self.cell).astype(np.int64)
        j = np.floor((points[:, 1] - self.origin[1]) / self.cell).astype(np.int64)
        return np.clip(i, 0, self.shape[0] - 1), np.clip(j, 0, self.shape[1] - 1)

    def plan_nearest(self, points: np.ndarray) -> np.ndarray:
        """The grid's partner of each point, by plan alone."""
        i, j = self.cells(points)
        return self.ids[i * self.shape[1] + j]

    def _search(self, queries: np.ndarray, out: np.ndarray) -> int:
        grid = (float(self.origin[0]), float(self.origin[1]), float(self.cell), *self.shape)
        return _read_grid(queries, grid, self.ids, self.points, self.spacing ** 2, out)


@numba.njit(cache=True, nogil=True)
def _read_grid(queries, grid, ids, points, spacing2, out):
    """`PlanGrid.plan_nearest` of each query, -1 where depth decides (the partner further
    off in depth than in plan and than the spacing); returns how many are -1. One pass,
    without numpy's temporaries."""
    ox, oy, h, nx, ny = grid
    deep = 0
    for t in range(queries.shape[0]):
        qx, qy, qz = queries[t, 0], queries[t, 1], queries[t, 2]
        i = min(max(int(np.floor((qx - ox) / h)), 0), nx - 1)
        j = min(max(int(np.floor((qy - oy) / h)), 0), ny - 1)
        k = ids[i * ny + j]
        gx, gy, gz = qx - points[k, 0], qy - points[k, 1], qz - points[k, 2]
        if gz * gz > max(gx * gx + gy * gy, spacing2):
            out[t] = -1
            deep += 1
        else:
            out[t] = k
    return deep


def nearest_index(points: np.ndarray, search: str = "grid",
                  cells: PlanCells | NearestCells | None = None) -> NearestIndex:
    """The `nearest` pairing's index of a cloud for `PcssConfig.nearest_search`, from the
    cloud's `cells` where given (`nearest_cells`)."""
    if search == "grid":
        return PlanGrid(points, cells)
    if search == "exact":
        return BucketNearest(points, cells)
    raise ValueError(f"unknown nearest search {search!r}")


def nearest_cells(points: np.ndarray, search: str) -> PlanCells | NearestCells:
    """What `nearest_index` needs of a cloud besides its points, for `search`: made once per
    keyframe with its feature maps and carried with them."""
    return PlanCells.of(points) if search == "grid" else NearestCells.of(points)

"""The exact k nearest neighbours of a 2.5-D cloud's own points, from plan buckets (numba).

A keyframe's crop is a swath: its points spread in plan and little in depth. Bucketed by
plan cell, a point's k nearest are among the points of the cells around it, and a bound
proves it: a point in a cell left out is at least that cell's plan distance from the query,
and the 3-D distance is never less. The search widens until the k-th distance found lies
within the gathered radius, so the result is the exact kNN whatever the slope. Ties are
broken by the lower index, as a brute-force sort by (distance, index) does. Points are
queried in cell order, so that each starts from the last one's k-th distance.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

# cells of this fraction of the plan radius that holds k points on a flat cloud: smaller
# cells fit the visited disc closer, more cells cost more bounds (0.35 and 0.7 measured
# no faster on demo keyframes)
CELL_FRAC = 0.5
# the fast path's band about the last query's k-th distance (relative): in cell order the
# k-th distance changes by less than this from one query to the next for 90 % of them
BAND = 0.07


@dataclass(frozen=True)
class PlanBuckets:
    """A cloud's points by plan cell: square cells of `cell` m from `origin`, `shape` cells;
    `order` lists the point indices cell by cell (by index within a cell), cell c holding
    `order[starts[c]:starts[c + 1]]`; `xyz` the points in that order, one coordinate a row."""

    origin: np.ndarray  # (2,)
    cell: float
    reach: float  # the plan radius that holds k points on a flat cloud of this density
    shape: tuple[int, int]
    order: np.ndarray  # (n,) int64
    starts: np.ndarray  # (cells + 1,) int64
    xyz: np.ndarray  # (3, n) points[order].T, each row contiguous

    @classmethod
    def of(cls, points: np.ndarray, k: int = 100) -> "PlanBuckets":
        """Buckets sized for k-nearest queries on the cloud's mean plan density."""
        pts = np.asarray(points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3 or not len(pts):
            raise ValueError(f"points must be (N, 3) with N > 0, got {pts.shape}")
        if not np.isfinite(pts).all():
            raise ValueError("points must be finite: a NaN or inf has no cell")
        xy = pts[:, :2]
        lo, hi = xy.min(axis=0), xy.max(axis=0)
        area = float(np.prod(np.maximum(hi - lo, 1e-6)))
        reach = float(np.sqrt(max(k, 1) * area / (np.pi * len(pts))))
        cell = max(CELL_FRAC * reach, float(np.max(hi - lo)) / 4096, 1e-6)
        shape = tuple(int(v) for v in np.floor((hi - lo) / cell) + 1)
        ij = np.minimum(np.floor((xy - lo) / cell).astype(np.int64), np.array(shape) - 1)
        flat = ij[:, 0] * shape[1] + ij[:, 1]
        order = np.argsort(flat, kind="stable")
        starts = np.searchsorted(flat[order], np.arange(shape[0] * shape[1] + 1))
        return cls(origin=lo, cell=cell, reach=reach, shape=shape, order=order,
                   starts=starts.astype(np.int64), xyz=np.ascontiguousarray(pts[order].T))

    @property
    def sorted_points(self) -> np.ndarray:
        """(n, 3) the points in cell order."""
        return np.ascontiguousarray(self.xyz.T)

    def knn(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """The k nearest points of each point in cell order, itself included and first:
        (squared distances (n, k), positions in cell order (n, k) int64); row t is the
        point `order[t]`, the other k - 1 in no particular order."""
        k = min(k, len(self.order))
        return _knn(k, self._grid(), self.order, self.starts, *self.xyz, self.reach)

    def _grid(self) -> tuple:
        return (float(self.origin[0]), float(self.origin[1]), float(self.cell),
                self.shape[0], self.shape[1])


@numba.njit(cache=True, nogil=True)
def _gather(qx, qy, qz, radius, grid, xs, ys, zs, starts, cand_d, cand_s):
    """Squared distances and sorted positions of the points in the cells that come within
    `radius` of the query in plan; their count. A point left out is at least `radius` off."""
    ox, oy, h, nx, ny = grid
    r2 = radius * radius
    count = 0
    i0 = max(int(np.floor((qx - radius - ox) / h)), 0)
    i1 = min(int(np.floor((qx + radius - ox) / h)), nx - 1)
    j0 = max(int(np.floor((qy - radius - oy) / h)), 0)
    j1 = min(int(np.floor((qy + radius - oy) / h)), ny - 1)
    for i in range(i0, i1 + 1):
        gx = max(ox + i * h - qx, 0.0, qx - ox - (i + 1) * h)
        for j in range(j0, j1 + 1):
            gy = max(oy + j * h - qy, 0.0, qy - oy - (j + 1) * h)
            if gx * gx + gy * gy >= r2:
                continue
            c = i * ny + j
            a, b = starts[c], starts[c + 1]
            for s in range(a, b):  # no loop-carried state: vectorised
                dx = xs[s] - qx
                dy = ys[s] - qy
                dz = zs[s] - qz
                cand_d[count + s - a] = dx * dx + dy * dy + dz * dz
                cand_s[count + s - a] = s
            count += b - a
    return count


@numba.njit(cache=True, nogil=True)
def _knn(k, grid, order, starts, xs, ys, zs, guess):
    """The k nearest of each point in cell order: row t for the point at sorted position t,
    neighbours as sorted positions, itself first."""
    n = xs.shape[0]
    d2_out = np.empty((n, k))
    id_out = np.empty((n, k), dtype=np.int64)
    cand_d, cand_s = np.empty(n), np.empty(n, dtype=np.int64)
    low_d, low_s = np.empty(n), np.empty(n, dtype=np.int64)
    band_d, band_s = np.empty(n), np.empty(n, dtype=np.int64)
    reach = guess
    for t in range(n):
        qx, qy, qz = xs[t], ys[t], zs[t]
        out_d, out_i = d2_out[t], id_out[t]
        # fast path: this query's k-th distance lies within BAND of the last one's; split the
        # candidates below the band and in it, and select in the band alone
        low, high = (reach * (1.0 - BAND)) ** 2, (reach * (1.0 + BAND)) ** 2
        count = _gather(qx, qy, qz, reach * (1.0 + BAND), grid, xs, ys, zs, starts,
                        cand_d, cand_s)
        nl, nb = 0, 0
        for u in range(count):
            d, s = cand_d[u], cand_s[u]
            low_d[nl], low_s[nl], band_d[nb], band_s[nb] = d, s, d, s
            nl += d < low
            nb += (d >= low) & (d < high)
        if nl >= k:  # all k below the band: select among those
            kth = _select(low_d, low_s, nl, k - 1)
            _emit(low_d, low_s, nl, k, kth, order, out_d, out_i)
        elif nl + nb >= k:  # the k-th in the band: select in it, take all below
            kth = _select(band_d, band_s, nb, k - 1 - nl)
            for u in range(nl):
                out_d[u], out_i[u] = low_d[u], low_s[u]
            _emit(band_d, band_s, nb, k - nl, kth, order, out_d[nl:], out_i[nl:])
        else:  # fewer than k within the band: widen by the density seen, then as needed
            radius = reach * (1.0 + BAND) * max(1.2, np.sqrt(k / (nl + nb + 1.0)))
            while True:
                count = _gather(qx, qy, qz, radius, grid, xs, ys, zs, starts, cand_d, cand_s)
                if count < k:  # too few within reach: widen (the whole grid in the end)
                    radius = radius * 2.0 + grid[2]
                    continue
                kth = _select(cand_d, cand_s, count, k - 1)
                if kth < radius * radius:  # every point left out is at least `radius` off
                    break
                radius = np.sqrt(kth) * (1.0 + 1e-9) + 1e-9
            _emit(cand_d, cand_s, count, k, kth, order, out_d, out_i)
        reach = max(np.sqrt(kth), 1e-9 * grid[2])
        for u in range(k):  # itself first
            if out_i[u] == t:
                out_i[u], out_i[0] = out_i[0], t
                out_d[u], out_d[0] = out_d[0], out_d[u]
                break
    return d2_out, id_out


@numba.njit(cache=True, nogil=True)
def _select(d, s, n, k):
    """The k-th smallest (0-based) of d[:n], moving d and s along with it so that d[:k + 1]
    holds the k + 1 smallest (Hoare's quickselect, middle pivot)."""
    lo, hi = 0, n - 1
    while lo < hi:
        pivot = d[(lo + hi) >> 1]
        i, j = lo, hi
        while i <= j:
            while d[i] < pivot:
                i += 1
            while d[j] > pivot:
                j -= 1
            if i <= j:
                d[i], d[j] = d[j], d[i]
                s[i], s[j] = s[j], s[i]
                i += 1
                j -= 1
        if k <= j:
            hi = j
        elif k >= i:
            lo = i
        else:
            break
    return d[k]


@numba.njit(cache=True, nogil=True)
def _emit(d, s, count, k, kth, order, out_d, out_i):
    """Write the k nearest of candidates d[:count] after `_select` put the k smallest first
    and the k-th at d[k - 1]: those as they are unless another candidate ties the k-th;
    then those below it and, of the tied, the lower point indices (order[s])."""
    unique = True
    for t in range(count):
        unique &= (d[t] != kth) | (t == k - 1)
    if unique:
        for t in range(k):
            out_d[t], out_i[t] = d[t], s[t]
        return
    n = 0
    tied = np.empty(count, dtype=np.int64)
    ties = 0
    for t in range(count):
        if d[t] < kth:
            out_d[n], out_i[n] = d[t], s[t]
            n += 1
        elif d[t] == kth:
            tied[ties] = s[t]
            ties += 1
    tied = tied[:ties][np.argsort(order[tied[:ties]])]
    for t in range(k - n):
        out_d[n + t], out_i[n + t] = kth, tied[t]

"""How far the estimate may have two keyframes' relative position wrong: the gate's sigma.

Dead reckoning alone gives sigma_DR(i, q), whose model knows correlated drift (a DVL scale
error, a compass deviation grow linearly with distance). Loops give short cuts: q can be
reached from i by DR from i to a loop's end a, the loop a-b, DR from b on, and so on. By the
triangle inequality on standard deviations (sigma(x + y) <= sigma(x) + sigma(y), whatever
their correlation) every such chain bounds sigma(x_q - x_i); the bound used is the
shortest chain (Dijkstra over the loops' keyframes). iSAM2's marginals are not used: its
odometry factors are independent increments, so its marginal grows like the square root of
the distance and underestimates correlated drift (on a survey whose DR jumps at turns it
was a fifth of the DR model's sigma and closed the gate on true revisits).
"""

from __future__ import annotations

from typing import Callable

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

# sigma_DR(earlier ids, later ids) element by element (keyframe ids; either may be one id,
# broadcast: the core's search passes its query so, not an array of copies to gather for)
PairSigma = Callable[[np.ndarray | int, np.ndarray | int], np.ndarray]


class RelativeSigma:
    """The shortest-chain bound above, as loops are added."""

    def __init__(self, dr_sigma: PairSigma) -> None:
        self.dr_sigma = dr_sigma
        self._loops: list[tuple[int, int, float]] = []

    def add_loop(self, i: int, j: int, sigma_m: float) -> None:
        """A loop between keyframes i < j whose horizontal position sigma is `sigma_m`."""
        self._loops.append((i, j, float(sigma_m)))

    def from_keyframe(self, base: int, upto: int) -> np.ndarray:
        """The bound (upto,) on sigma(x_base - x_k) for keyframes k < upto (base < upto)."""
        ks = np.arange(upto)
        direct = self._dr(np.minimum(ks, base), np.maximum(ks, base))
        if not self._loops:
            return direct
        loops = np.array(self._loops)
        nodes = np.unique(np.r_[loops[:, :2].astype(np.int64).ravel(), base])
        nodes = nodes[nodes < upto]
        if len(nodes) < 2:
            return direct
        idx = {int(k): n for n, k in enumerate(nodes)}
        # chain edges between consecutive nodes (DR), loop edges, both ways
        inside = [(idx[int(i)], idx[int(j)], s) for i, j, s in self._loops if j < upto]
        li, lj, ls = (np.array(c) for c in zip(*inside)) if inside else (np.zeros(0),) * 3
        rows = np.r_[np.arange(len(nodes) - 1), li].astype(np.int64)
        cols = np.r_[np.arange(1, len(nodes)), lj].astype(np.int64)
        w = np.maximum(np.r_[self._dr(nodes[:-1], nodes[1:]), ls], 1e-9)  # 0 is no edge to csgraph
        key, where = np.unique(np.minimum(rows, cols) * len(nodes) + np.maximum(rows, cols),
                               return_inverse=True)
        shortest = np.full(len(key), np.inf)
        np.minimum.at(shortest, where, w)  # parallel edges: the shortest (csgraph would add them)
        graph = coo_matrix((shortest, divmod(key, len(nodes))), shape=(len(nodes),) * 2).tocsr()
        dist = dijkstra(graph, directed=False, indices=idx[base])
        # every keyframe through its neighbouring nodes in survey order
        prev = np.clip(np.searchsorted(nodes, ks, side="right") - 1, 0, len(nodes) - 1)
        nxt = np.clip(np.searchsorted(nodes, ks, side="left"), 0, len(nodes) - 1)
        via_prev = np.where(nodes[prev] <= ks,
                            dist[prev] + self._dr(np.minimum(nodes[prev], ks), ks), np.inf)
        via_next = np.where(nodes[nxt] >= ks,
                            dist[nxt] + self._dr(ks, np.maximum(nodes[nxt], ks)), np.inf)
        return np.minimum(direct, np.minimum(via_prev, via_next))

    def _dr(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        a, b = np.asarray(a, dtype=np.int64), np.asarray(b, dtype=np.int64)
        return self.dr_sigma(a, b) if len(a) else np.zeros(0)

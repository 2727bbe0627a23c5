"""Exact k nearest neighbours of a cloud's own points, the feature maps' hot spot.

small_gicp's KD-tree (nanoflann) returns the same neighbours as scipy's cKDTree and measured
1.6x faster for the M = 100 query of a keyframe (8192 points, one thread). Only for queries
on or near the indexed cloud: for a query cloud 1 km away it measured 20-60x slower than
cKDTree, so the exact pairing of two keyframes (`similarity.ExactNearest`) uses another
tree, pykdtree's.
"""

from __future__ import annotations

import numpy as np
import small_gicp


class NeighbourIndex:
    """KD-tree over (n, 3) points; `query` gives distances and indices, nearest first."""

    def __init__(self, points: np.ndarray) -> None:
        self._cloud = small_gicp.PointCloud(np.ascontiguousarray(points, dtype=np.float64))
        self._tree = small_gicp.KdTree(self._cloud, num_threads=1)

    def query(self, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """(distances (m, k), indices (m, k) int64) of each query's k nearest points."""
        idx, sq = self._tree.batch_knn_search(np.ascontiguousarray(queries, dtype=np.float64), k)
        return np.sqrt(sq), idx.astype(np.int64)

"""False-loop injection: how much do wrong loop factors that got through hurt the graph?"""

from __future__ import annotations

import numpy as np

from bathyslam.geometry import euler_to_matrix, make_poses
from bathyslam.graph import Edge


def false_loops(true_xy: np.ndarray, count: int, half_size_m: float, covariance: np.ndarray,
                rng: np.random.Generator) -> list[Edge]:
    """`count` loop factors between random keyframe pairs truly more than 2 d apart, each
    claiming the later keyframe lies within d/2 of the earlier one at a random heading (a
    perceptual alias), with a covariance as confident as a real loop's."""
    i, j = np.triu_indices(len(true_xy), k=1)
    far = np.linalg.norm(true_xy[i] - true_xy[j], axis=1) > 2 * half_size_m
    i, j = i[far], j[far]
    pick = rng.choice(len(i), size=min(count, len(i)), replace=False)
    edges = []
    for k in pick:
        xy = rng.uniform(-half_size_m / 2, half_size_m / 2, 2)
        yaw = rng.uniform(-np.pi, np.pi)
        T = make_poses(euler_to_matrix(0.0, 0.0, yaw), np.array([xy[0], xy[1], 0.0]))
        edges.append(Edge(int(i[k]), int(j[k]), T, covariance))
    return edges

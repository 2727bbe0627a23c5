"""MapClosures (Gupta et al., PRBonn; pip package `map-closures`) as a loop-detection
baseline: each keyframe crop becomes a ground-aligned density map whose ORB features are
matched against the earlier maps; score = the number of RANSAC inliers (0 when the pair is
not among its closures). Optional: `pip install 'bathyslam[baselines]'`."""

from __future__ import annotations

import numpy as np

# the package's default density-map cell, for ~50 m maps
LIDAR_RESOLUTION_M, LIDAR_RANGE_M = 0.5, 50.0


class MapClosuresBaseline:
    """Baseline interface: keyframe crops in, one score per candidate pair out."""

    name = "MapClosures"
    requires = "map_closures"

    def __init__(self, half_size_m: float) -> None:
        self.resolution_m = LIDAR_RESOLUTION_M * half_size_m / LIDAR_RANGE_M

    def score_pairs(self, keyframes: list, pairs: np.ndarray) -> np.ndarray:
        from map_closures.config import MapClosuresConfig
        from map_closures.map_closures import MapClosures

        closures = MapClosures(MapClosuresConfig(density_map_resolution=self.resolution_m))
        inliers: dict[tuple[int, int], int] = {}
        wanted = {int(j) for _, j in pairs}
        for k in range(int(np.max(pairs)) + 1):
            local = keyframes[k].points - keyframes[k].position
            found = closures.get_closures(k, np.ascontiguousarray(local))
            if k in wanted:
                for c in found:
                    i, j = sorted((int(c.source_id), int(c.target_id)))
                    inliers[(i, j)] = max(inliers.get((i, j), 0), int(c.number_of_inliers))
        return np.array([inliers.get((int(i), int(j)), 0) for i, j in pairs], dtype=float)

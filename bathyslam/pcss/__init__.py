"""The paper's PCSS loop detector: feature maps, similarity, keyframe database.

Public API for your own submaps:

    from bathyslam.pcss import feature_maps, similarity
    maps = feature_maps(points)            # six maps of an (N, 3) cloud
    sim = similarity(cloud_a, cloud_b)     # sim.gamma, sim["N_mu"], ...
    score = place_score(cloud_a, cloud_b)  # position-free: same seabed, wherever the crops are
"""

from bathyslam.pcss.features import MAP_NAMES, FeatureMaps, feature_maps
from bathyslam.pcss.place import place_score
from bathyslam.pcss.similarity import Similarity, similarity

__all__ = ["MAP_NAMES", "FeatureMaps", "Similarity", "feature_maps", "place_score", "similarity"]

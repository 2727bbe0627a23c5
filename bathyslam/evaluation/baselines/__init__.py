"""Loop-detection baselines with one interface (`score_pairs(keyframes, pairs) -> scores`,
higher = more similar), run on the very keyframes and pairs PCSS is scored on."""

from bathyslam.evaluation.baselines.keypoints import SiftKeypoints
from bathyslam.evaluation.baselines.map_closures import MapClosuresBaseline
from bathyslam.evaluation.baselines.scan_context import ScanContext

__all__ = ["MapClosuresBaseline", "ScanContext", "SiftKeypoints"]

"""Loop-detection baselines with one interface (`score_pairs(keyframes, pairs) -> scores`,
higher = more similar), run on the very keyframes and pairs PCSS is scored on. Each names
the module it `requires`; those from the `baselines` extra are skipped when it is missing."""

from bathyslam.evaluation.baselines.keypoints import SiftKeypoints
from bathyslam.evaluation.baselines.map_closures import MapClosuresBaseline
from bathyslam.evaluation.baselines.scan_context import ScanContext

from bathyslam.extras import INSTALL, available

__all__ = ["MapClosuresBaseline", "ScanContext", "SiftKeypoints", "baselines"]


def baselines(half_size_m: float) -> list[tuple[object, str | None]]:
    """Every baseline with, when its optional package is missing, what to install (else None)."""
    out = []
    for cls in (ScanContext, SiftKeypoints, MapClosuresBaseline):
        missing = cls.requires is not None and not available(cls.requires)
        out.append((cls(half_size_m), INSTALL[cls.requires] if missing else None))
    return out

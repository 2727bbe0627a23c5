"""Each stage's statistics as a frozen value: what the stage produced, in the units people
read. `stage_log.StageLog` keeps them, report.json's `stages` is written from them (`entry`),
and the benchmark and tests read their fields."""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from bathyslam.calibration import CalibrationFit
from bathyslam.core import SlamResult
from bathyslam.graph import FixOutcome
from bathyslam.heading import HeadingFit
from bathyslam.loops import counts, rejection_reasons
from bathyslam.mapping import Consistency


class Stats:
    """A stage's statistics; `entry` is its report.json form (plain JSON values)."""

    def entry(self) -> dict[str, Any]:
        return {f.name: _plain(getattr(self, f.name)) for f in fields(self)}


def _plain(value: Any) -> Any:
    """A field's JSON form: the domain objects by their own summaries."""
    if isinstance(value, (HeadingFit, CalibrationFit, FixOutcome)):
        return value.summary()
    if isinstance(value, Consistency):
        return value.metrics()
    if isinstance(value, tuple):
        return [_plain(v) for v in value]
    return value


@dataclass(frozen=True)
class SurveyStats(Stats):
    pings: int
    soundings: int


@dataclass(frozen=True)
class NavigationStats(Stats):
    mode: str  # "filter" or "provided"
    distance_m: float
    jumps: int  # steps in the navigation the submaps do not accumulate across
    largest_jump_m: float


@dataclass(frozen=True)
class SubmapStats(Stats):
    keyframes: int
    skipped_too_few_points: int
    no_loops_because: str | None = None  # under two keyframes: why, in words


@dataclass(frozen=True)
class DetectionStats(Stats):
    feature_seconds: float
    retrieval_top_k: int
    pairs_scored: int
    loops: int  # pairs above the threshold (or proposed by the place search)
    pairs_per_keyframe: float
    windows: int
    place_proposals: int
    place_past_gate: int

    @classmethod
    def of(cls, result: SlamResult, *, keyframes: int, retrieval_top_k: int) -> DetectionStats:
        loops = result.loops
        return cls(feature_seconds=result.seconds.features, retrieval_top_k=retrieval_top_k,
                   pairs_scored=len(loops), loops=sum(r.is_loop for r in loops),
                   pairs_per_keyframe=round(len(loops) / max(keyframes, 1), 2),
                   windows=result.windows,
                   place_proposals=sum(r.place_score is not None for r in loops),
                   place_past_gate=sum(r.past_gate for r in loops))


@dataclass(frozen=True)
class VerificationStats(Stats):
    max_per_query: int
    verified: int
    accepted: int
    rejected: int
    reasons: dict[str, int]  # rejections by the first two words of their reason
    seconds_per_loop: float

    @classmethod
    def of(cls, result: SlamResult, *, max_per_query: int) -> VerificationStats:
        n, verified = counts(result.loops), sum(r.verification is not None for r in result.loops)
        return cls(max_per_query=max_per_query, verified=verified,
                   accepted=n["accepted"] + n["dropped"], rejected=n["rejected"],
                   reasons=rejection_reasons(result.loops),
                   seconds_per_loop=round(result.seconds.verification / verified, 4)
                   if verified else 0.0)


@dataclass(frozen=True)
class GraphStats(Stats):
    keyframes: int
    odometry_factors: int
    tilt_factor_sigma_deg: float | None  # None: no tilt factors
    depth_factor_sigma_m: float | None  # None: no depth factors
    loop_factors: int
    loops_dropped: int
    loops_lone: int
    loops_kept: int
    initial_error: float
    final_error: float
    loops_down_weighted: int  # kept with a robust weight under 0.5
    heading: HeadingFit | None
    calibration: CalibrationFit | None
    fixes: tuple[FixOutcome, ...]

    @classmethod
    def of(cls, result: SlamResult) -> GraphStats:
        g, absolute = result.graph, result.absolute
        return cls(keyframes=len(g.poses), odometry_factors=len(result.odometry),
                   tilt_factor_sigma_deg=(None if absolute.tilt_rad is None
                                          else float(np.degrees(absolute.tilt_rad))),
                   depth_factor_sigma_m=absolute.depth_m, loop_factors=len(g.loop_weights),
                   loops_dropped=int(np.sum(~g.kept)), loops_lone=int(np.sum(g.lone)),
                   loops_kept=int(np.sum(g.kept)), initial_error=g.initial_error,
                   final_error=g.final_error,
                   loops_down_weighted=int(np.sum(g.loop_weights[g.kept] < 0.5)),
                   heading=g.heading, calibration=g.calibration, fixes=g.fixes)


@dataclass(frozen=True)
class MappingStats(Stats):
    survey_lines: int
    cell_m: float  # the consistency grid's
    before: Consistency
    after: Consistency
    products: dict[str, Any]  # `products.products_entry`: the files and what they hold


@dataclass(frozen=True)
class VisualisationStats(Stats):
    path: str
    megabytes: float

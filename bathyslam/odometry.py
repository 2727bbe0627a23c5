"""What dead reckoning tells the SLAM core about its keyframes: the odometry edges, the DR
sigma between any two keyframes (the search's gate), the absolute factors' sigmas, the
prior on the start, the fixes, and what the batch solve carries as variables of its own."""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial

import numpy as np

from bathyslam.absolute import Absolute, Fix, StartPrior, keyframe_fixes
from bathyslam.batch import BatchModel
from bathyslam.calibration import CalibrationPrior, drift_knots, track_directions
from bathyslam.config import BathySlamConfig
from bathyslam.graph import Edge, odometry_edges
from bathyslam.heading import HeadingModel, HeadingTrack
from bathyslam.navigation import DeadReckoning
from bathyslam.uncertainty import PairSigma

MAX_DRIFT_KNOTS = 16  # the DVL scale's drift: each knot costs the batch solve a linearisation


@dataclass(frozen=True)
class Odometry:
    """What dead reckoning says about the keyframes: DR poses, the odometry edges between
    consecutive ones, and `sigma_m(a, b)`, the DR horizontal sigma of keyframe b's position
    relative to keyframe a's, element by element (b not earlier than a; either may be one
    keyframe); the sigmas of what it measures absolutely (tilt, depth) and of its start; the
    survey's fixes on their keyframes; and what the batch solve carries as variables of its
    own (its heading error, the DVL's calibration)."""

    poses: np.ndarray  # (K, 4, 4)
    edges: tuple[Edge, ...]
    sigma_m: PairSigma
    absolute: Absolute
    batch: BatchModel | None = None
    start: StartPrior | None = None
    fixes: tuple[Fix, ...] = ()

    @classmethod
    def from_dead_reckoning(cls, dr: DeadReckoning, pings: np.ndarray, config: BathySlamConfig,
                            *, ping_time_s: np.ndarray | None = None, fixes=None) -> "Odometry":
        """`fixes` (`survey.FixData`) need the pings' times `ping_time_s`."""
        nav, graph = dr.config, config.graph
        poses = dr.poses[pings]
        edges = odometry_edges(poses, pings, dr.relative_covariance, graph)
        batch_edges = odometry_edges(
            poses, pings, partial(dr.relative_covariance, scale=not graph.calibration,
                                  heading=graph.heading_model == "none"), graph)
        tilt_rad, depth_m = dr.absolute_sigmas
        fixes = keyframe_fixes(fixes, dr.poses, ping_time_s, pings, dr.relative_horizontal_sigma)
        distances = dr.distance_m[pings]
        knots = (drift_knots(float(distances[-1] - distances[0]), graph.scale_drift_knot_m,
                             MAX_DRIFT_KNOTS)
                 if graph.scale_drift_knot_m > 0 and len(pings) else ())
        walk = np.radians(1.0) ** 2 * nav.heading_walk_deg2_per_km / 1e3
        heading = HeadingModel(start_rad=np.radians(nav.heading_bias_sigma_deg),
                               walk_rad2_per_m=walk, white_rad=np.radians(nav.heading_white_deg))
        batch = BatchModel(covariances=tuple(e.covariance for e in batch_edges),
                           directions=track_directions(dr.poses, pings),
                           distances_m=distances - (distances[0] if len(pings) else 0.0),
                           calibration=CalibrationPrior(
                               scale=nav.dvl_scale_sigma,
                               misalignment_rad=np.radians(nav.dvl_misalignment_sigma_deg),
                               swath_scale=graph.swath_scale_sigma if len(fixes) >= 2 else 0.0,
                               knots_m=knots),
                           heading=heading, track=HeadingTrack.of(poses, distances),
                           deviation_rad=np.radians(nav.compass_deviation_sigma_deg))
        start = StartPrior(tilt_rad=np.radians(graph.prior_sigma_deg),
                           yaw_rad=np.radians(graph.prior_sigma_deg),
                           position_m=max(graph.prior_sigma_m, nav.initial_position_sigma_m))
        return cls(poses=poses, edges=tuple(edges),
                   sigma_m=lambda a, b: dr.relative_horizontal_sigma(pings[a], pings[b]),
                   absolute=Absolute(tilt_rad=tilt_rad, depth_m=depth_m), batch=batch, start=start,
                   fixes=fixes)

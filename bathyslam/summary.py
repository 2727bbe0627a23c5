"""What `info` prints: a survey's size, timing, coverage and which sensors it carries."""

from __future__ import annotations

from typing import Any

import numpy as np

from bathyslam.geometry import track_length
from bathyslam.survey import Survey


def _rate(t: np.ndarray) -> float:
    return float(1.0 / np.median(np.diff(t))) if len(t) > 1 else float("nan")


def survey_summary(survey: Survey, *, threads: int = 1) -> dict[str, Any]:
    """Plain numbers describing a survey (JSON-friendly), keyed by what they mean; the
    soundings' extent is found on `threads` threads."""
    beams = survey.beams_per_ping()
    t = survey.ping_time_s
    out: dict[str, Any] = {
        "name": survey.meta.get("name", "?"),
        "source": survey.meta.get("source", "?"),
        "pings": survey.n_pings,
        "empty_pings": int((beams == 0).sum()),
        "soundings": survey.n_soundings,
        "beams_per_ping_median": float(np.median(beams)) if len(beams) else 0.0,
        "start_time_s": float(t[0]) if len(t) else float("nan"),
        "duration_s": float(t[-1] - t[0]) if len(t) else 0.0,
        "ping_rate_hz": _rate(t),
        "ground_truth": survey.true_poses is not None,
        "provided_navigation": survey.provided_poses is not None,
        "crs": survey.meta.get("crs"),
        "origin_m": survey.meta.get("origin_m", [0.0, 0.0]),
    }
    if "origin_wgs84" in survey.meta:
        out["origin_wgs84"] = survey.meta["origin_wgs84"]
    for key in ("byte_order", "datagrams", "depth_datagrams"):
        if key in survey.meta:
            out[key] = survey.meta[key]
    poses = survey.true_poses if survey.true_poses is not None else survey.provided_poses
    if poses is not None and len(poses):
        out["poses_from"] = "ground truth" if survey.true_poses is not None else "provided navigation"
        out["track_length_m"] = track_length(poses[:, :3, 3])
        if survey.n_soundings:
            lo, hi = survey.world_extent(poses, threads=threads)
            out["extent_m"] = {"x": [float(lo[0]), float(hi[0])], "y": [float(lo[1]), float(hi[1])]}
            out["depth_range_m"] = [float(-hi[2]), float(-lo[2])]
    sensors = {}
    if survey.imu is not None:
        sensors["imu"] = {"samples": len(survey.imu.t_s), "rate_hz": _rate(survey.imu.t_s)}
    if survey.dvl is not None:
        sensors["dvl"] = {"samples": len(survey.dvl.t_s), "rate_hz": _rate(survey.dvl.t_s),
                          "bottom_lock_fraction": float(np.mean(survey.dvl.valid))}
    if survey.depth is not None:
        sensors["depth"] = {"samples": len(survey.depth.t_s), "rate_hz": _rate(survey.depth.t_s)}
    out["sensors"] = sensors
    for key in ("dropped", "mbes_stats"):
        if key in survey.meta:
            out[key] = survey.meta[key]
    return out

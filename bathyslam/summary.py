"""What `info` prints: a survey's size, timing, coverage and which sensors it carries, with
what mbinfo users look for (UTC start and end, lat/lon bounds, mean speed, headings, good and
flagged soundings, the vertical reference)."""

from __future__ import annotations

from typing import Any

import numpy as np

from bathyslam.clock import is_posix, iso_times
from bathyslam.crs import Georef
from bathyslam.geometry import track_length
from bathyslam.survey import Survey
from bathyslam.truth import Truth



def _rate(t: np.ndarray) -> float:
    return float(1.0 / np.median(np.diff(t))) if len(t) > 1 else float("nan")


def survey_summary(survey: Survey, truth: Truth | None = None, *, threads: int = 1
                   ) -> dict[str, Any]:
    """Plain numbers describing a survey (JSON-friendly), keyed by what they mean; the track
    and extent come from its `truth` where known, else from its own navigation; the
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
        "ground_truth": truth is not None,
        "provided_navigation": survey.provided_poses is not None,
        "crs": survey.meta.get("crs"),
        "origin_m": survey.meta.get("origin_m", [0.0, 0.0]),
    }
    if "origin_wgs84" in survey.meta:
        out["origin_wgs84"] = survey.meta["origin_wgs84"]
    if is_posix(t):
        out["start_utc"], out["end_utc"] = iso_times(t[[0, -1]])
    if len(beams):
        out["beams_per_ping"] = [int(beams.min()), float(np.median(beams)), int(beams.max())]
    out["vertical_reference"] = survey.meta.get("vertical_reference", "unknown")
    flagged = 0 if survey.withheld is None else len(survey.withheld.ping)
    total = survey.n_soundings + flagged + sum(survey.meta.get("dropped", {}).values())
    if total:
        out["soundings_good_pct"] = 100.0 * survey.n_soundings / total
        out["soundings_flagged_pct"] = 100.0 * flagged / total
        out["soundings_withheld"] = flagged
    for key in ("byte_order", "datagrams", "depth_datagrams"):
        if key in survey.meta:
            out[key] = survey.meta[key]
    poses = truth.poses if truth is not None else survey.provided_poses
    if poses is not None and len(poses):
        out["poses_from"] = "ground truth" if truth is not None else "provided navigation"
        out["track_length_m"] = track_length(poses[:, :3, 3])
        if len(t) > 1 and t[-1] > t[0]:
            out["mean_speed_mps"] = out["track_length_m"] / float(t[-1] - t[0])
        out.update(_headings_and_bounds(survey, poses))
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


def _headings_and_bounds(survey: Survey, poses: np.ndarray) -> dict[str, Any]:
    """Heading at the start and the end and the arc holding every heading (deg, clockwise
    from north: true with a CRS, else the grid's), and with a CRS the lat/lon bounds of the
    track and each ping's outermost soundings."""
    grid = (90.0 - np.degrees(np.arctan2(poses[:, 1, 0], poses[:, 0, 0]))) % 360.0
    crs = survey.meta.get("crs")
    georef = Georef(crs, tuple(survey.meta.get("origin_m", (0.0, 0.0)))) if crs else None
    heading = grid if georef is None else (grid + georef.grid_factors(
        poses[:, 0, 3], poses[:, 1, 3])[0]) % 360.0
    ordered = np.sort(heading)
    gaps = np.diff(np.r_[ordered, ordered[0] + 360.0])
    widest = int(np.argmax(gaps))  # the arc is the circle less its widest empty gap
    out: dict[str, Any] = {"heading_deg": {
        "north": "true" if georef else "grid", "start": float(heading[0]),
        "end": float(heading[-1]),
        "arc": [float(ordered[(widest + 1) % len(ordered)]), float(ordered[widest])]}}
    if georef is None:
        return out
    counts = survey.beams_per_ping()
    has = np.flatnonzero(counts > 0)
    ends = np.r_[survey.ping_offsets[has], survey.ping_offsets[has + 1] - 1]
    pings = np.r_[has, has]
    edge = np.einsum("nij,nj->ni", poses[pings, :3, :3], survey.soundings[ends]) + poses[pings, :3,
                                                                                         3]
    xy = np.vstack([poses[:, :2, 3], edge[:, :2]])
    lat, lon = georef.to_wgs84(xy[:, 0], xy[:, 1])
    out["lat_deg"], out["lon_deg"] = [float(lat.min()), float(lat.max())], \
        [float(lon.min()), float(lon.max())]
    return out


"""The corrected navigation back out, for the tools a survey goes on to: the track as GeoJSON
(RFC 7946: WGS84 lon/lat, one LineString per run of a survey line or a turn, so QGIS opens it
at once) and a CSV per ping (UTC time, lat, lon, true heading, depth and the correction the
run applied, east and north).

A survey without a CRS (simulated, or projected without `dataset.crs`) is not on the Earth:
its CSV gives local x, y and grid headings instead, and no GeoJSON is written.
"""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

import numpy as np

from bathyslam.clock import iso_times
from bathyslam.crs import Georef
from bathyslam.outputs import write_text
from bathyslam.survey import Survey

DECIMALS = 8  # of a degree in the GeoJSON: about a millimetre


def write_track(folder_path, survey: Survey, dr: np.ndarray, corrected: np.ndarray,
                lines: np.ndarray, *, name: str = "after") -> list[str]:
    """navigation_<name>.csv and, for a survey on the Earth, track_<name>.geojson; returns
    the files written (`folder_path(file)` gives each one's path)."""
    crs = survey.meta.get("crs")
    georef = Georef(crs, tuple(survey.meta.get("origin_m", (0.0, 0.0)))) if crs else None
    files = [f"navigation_{name}.csv"]
    write_navigation_csv(folder_path(files[0]), survey.ping_time_s, dr, corrected, georef)
    if georef is not None:
        files.append(f"track_{name}.geojson")
        write_geojson(folder_path(files[1]), survey, corrected, lines, georef)
    return files


def _headings(poses: np.ndarray, georef: Georef | None) -> np.ndarray:
    """Heading (deg clockwise from north) of each pose: true with a CRS, else the grid's."""
    grid = (90.0 - np.degrees(np.arctan2(poses[:, 1, 0], poses[:, 0, 0]))) % 360.0
    if georef is None:
        return grid
    convergence, _ = georef.grid_factors(poses[:, 0, 3], poses[:, 1, 3])
    return (grid + convergence) % 360.0


def write_navigation_csv(path: Path, t_s: np.ndarray, dr: np.ndarray, corrected: np.ndarray,
                         georef: Georef | None) -> Path:
    """One row per ping: time, position (lat/lon, or local x/y without a CRS), heading,
    depth (positive down) and the correction east/north (m) from the dead reckoning."""
    x, y = corrected[:, 0, 3], corrected[:, 1, 3]
    shift = corrected[:, :2, 3] - dr[:, :2, 3]
    heading, depth = _headings(corrected, georef), -corrected[:, 2, 3]
    buffer = io.StringIO()
    out = csv.writer(buffer, lineterminator="\n")
    if georef is not None:
        lat, lon = georef.to_wgs84(x, y)
        out.writerow(["time_utc", "lat_deg", "lon_deg", "heading_true_deg", "depth_m",
                      "correction_east_m", "correction_north_m"])
        position = zip(np.round(lat, DECIMALS), np.round(lon, DECIMALS))
    else:
        out.writerow(["time", "x_m", "y_m", "heading_grid_deg", "depth_m",
                      "correction_east_m", "correction_north_m"])
        position = zip(np.round(x, 3), np.round(y, 3))
    for t, (a, b), h, d, (e, n) in zip(iso_times(t_s), position, np.round(heading, 4),
                                       np.round(depth, 3), np.round(shift, 3)):
        out.writerow([t, a, b, h, d, e, n])
    return write_text(path, buffer.getvalue())


def write_geojson(path: Path, survey: Survey, corrected: np.ndarray, lines: np.ndarray,
                  georef: Georef) -> Path:
    """A FeatureCollection of LineStrings, one per run of pings of one survey line (or one
    turn, line null), each with its file, times and ping range."""
    lat, lon = georef.to_wgs84(corrected[:, 0, 3], corrected[:, 1, 3])
    files = survey.meta.get("files") or [survey.meta.get("source", "")]
    per_file = survey.ping_file if survey.ping_file is not None else np.zeros(survey.n_pings, int)
    key = np.stack([lines, per_file], axis=1)
    starts = np.flatnonzero(np.r_[True, np.any(key[1:] != key[:-1], axis=1)])
    ends = np.r_[starts[1:], survey.n_pings]
    times = iso_times(survey.ping_time_s)
    features = []
    for a, b in zip(starts, ends):
        b_incl = min(b + 1, survey.n_pings)  # join each run to the next one's first ping
        coords = np.round(np.column_stack([lon[a:b_incl], lat[a:b_incl]]), DECIMALS)
        if len(coords) == 1:
            coords = np.vstack([coords, coords])
        features.append({"type": "Feature", "geometry": {
            "type": "LineString", "coordinates": coords.tolist()},
            "properties": {"line": None if lines[a] < 0 else int(lines[a]),
                           "file": Path(str(files[int(per_file[a])])).name,
                           "first_ping": int(a), "last_ping": int(b - 1),
                           "start_time": times[a], "end_time": times[b - 1]}})
    collection = {"type": "FeatureCollection", "features": features}
    return write_text(path, json.dumps(collection, separators=(",", ":")) + "\n")

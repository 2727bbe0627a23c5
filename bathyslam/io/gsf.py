"""GSF (Generic Sensor Format) swath bathymetry through `gsfu` (pure Python, extra `formats`).

Chosen by measurement on the real sample (docs/formats.md): gsfu gives the right position
(gsfpy 2.0 swaps latitude and longitude; themachinethatgoesping indexes GSF but returns no
pings; bluemvmt-gsf decodes through JSON). Each ping record carries its own position,
heading and levelled beam arrays (depth down, across-track starboard, along-track); beams
flagged "ignore" (bit 0 of the beam flags) are withheld: in the LAZ, in no grid.
"""

from __future__ import annotations

import re
import struct
from pathlib import Path

import numpy as np

from bathyslam.errors import SurveyFormatError
from bathyslam.extras import require
from bathyslam.io.swath import Swaths, swaths_to_survey
from bathyslam.survey import Survey


VERTICAL_REFERENCE = "GSF depth as processed (the water surface unless tide-corrected)"


def read_gsf(path: str | Path, crs: str = "auto") -> Survey:
    """Read the swath bathymetry pings of a GSF file into a Survey with levelled soundings."""
    path = Path(path)
    gsfu = require("GSFU.gsfu", "reading GSF")
    if not path.is_file() or path.stat().st_size == 0:
        raise SurveyFormatError(f"{path}: {'empty file' if path.is_file() else 'file not found'}")
    times, lats, lons, heads, beams, flagged = [], [], [], [], [], []
    offset = 0
    try:
        reader = gsfu.gsf(str(path))
        for _, offset, ping in reader.iter_records("SWATH_BATHYMETRY_PING"):
            b = ping["Beams"]
            depth = np.asarray(b.get("Depth_m"), dtype=np.float64)
            n = depth.size
            across = _beam(b, "AcrossTrack_m", n)
            along = _beam(b, "AlongTrack_m", n)
            flags = b.get("BeamFlags")
            ignore = np.zeros(n, bool) if flags is None else (np.asarray(flags) & 0x01) != 0
            flagged.append(ignore.astype(np.uint8))  # WITHHELD_REASONS[1]
            beams.append(np.column_stack([along, across, depth]))
            times.append(_posix(ping["PingTime"]))
            lats.append(ping["Latitude_deg"])
            lons.append(ping["Longitude_deg"])
            heads.append(ping["Heading_deg"])
        reader.closeFile()
    except (gsfu.GSFError, struct.error, IndexError, ValueError, KeyError, TypeError) as err:
        named = re.search(r"byte offset (\d+)", str(err))  # gsfu names the record it could not read
        at = int(named.group(1)) if named else offset  # else: the last ping record read
        why = " ".join(str(err).replace(f" in {path}", "").split())
        raise SurveyFormatError(f"{path}: byte {at}: not a readable GSF record "
                                f"({type(err).__name__}: {why})"[:300]) from None
    counts = np.array([len(b) for b in beams], dtype=np.int64)
    xyz = np.concatenate(beams) if beams else np.zeros((0, 3))
    t = np.array(times)
    sw = Swaths(time_s=t, offsets=np.concatenate([[0], np.cumsum(counts)]),
                along_m=xyz[:, 0], across_m=xyz[:, 1], depth_m=xyz[:, 2],
                heading_deg=np.array(heads, dtype=np.float64), ref_up_m=np.zeros(len(t)),
                fix_time_s=t, fix_lat_deg=np.array(lats, dtype=np.float64),
                fix_lon_deg=np.array(lons, dtype=np.float64),
                flag=np.concatenate(flagged) if flagged else np.zeros(0, np.uint8))
    survey = swaths_to_survey(sw, path=path, source=f"gsf {path.name}", crs=crs,
                              vertical_reference=VERTICAL_REFERENCE)
    survey.meta["depth_datagrams"] = len(times)
    return survey


def _beam(beams: dict, key: str, n: int) -> np.ndarray:
    values = beams.get(key)
    if values is None:
        raise ValueError(f"ping without {key}")
    values = np.asarray(values, dtype=np.float64)
    if values.shape != (n,):
        raise ValueError(f"{key} has {values.size} beams, depth has {n}")
    return values


def _posix(iso: str) -> float:
    """POSIX seconds of gsfu's ISO time ('2016-03-23T18:55:53.856000+00:00', UTC)."""
    return float(np.datetime64(iso.replace("+00:00", ""), "ns").astype(np.int64)) * 1e-9


def write_gsf(path: str | Path, survey: Survey, poses: np.ndarray, georef) -> Path:
    """Write `survey` georeferenced by `poses` (local frame of `georef`) as GSF swath pings:
    levelled along/across/depth (below z = 0) around each ping, its position and true heading
    (the grid's convergence and scale undone, as a vendor file holds them)."""
    gsfu = require("GSFU.gsfu", "writing GSF")
    world = survey.world_soundings(poses)
    lat, lon = georef.to_wgs84(poses[:, 0, 3], poses[:, 1, 3])
    yaw = np.arctan2(poses[:, 1, 0], poses[:, 0, 0])
    convergence, scale = georef.grid_factors(poses[:, 0, 3], poses[:, 1, 3])
    path = Path(path)
    writer = gsfu.gsf(str(path))
    writer.write_header()
    for k in range(survey.n_pings):
        w = world[survey.ping_offsets[k]:survey.ping_offsets[k + 1]]
        dx, dy = w[:, 0] - poses[k, 0, 3], w[:, 1] - poses[k, 1, 3]
        c, s = np.cos(yaw[k]) / scale[k], np.sin(yaw[k]) / scale[k]
        ping = gsfu.new_swath_bathymetry_ping()
        ping.update(PingTime=float(survey.ping_time_s[k]), Latitude_deg=float(lat[k]),
                    Longitude_deg=float(lon[k]), NumberBeams=len(w),
                    Heading_deg=float((np.degrees(np.pi / 2 - yaw[k]) + convergence[k]) % 360.0))
        ping["Beams"] = {"Depth_m": -w[:, 2], "AlongTrack_m": c * dx + s * dy,
                         "AcrossTrack_m": s * dx - c * dy}
        writer.write_swath_bathymetry_ping(ping)
    writer.closeFile()
    return path

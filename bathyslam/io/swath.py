"""From the swaths of vendor files (GSF, Kongsberg .all / .kmall, XTF) to a `Survey`.

GSF and Kongsberg give each sounding attitude-compensated: along-track (forward),
across-track (starboard) and depth (down) in a level frame aligned with the heading, relative
to a reference point whose position comes in geographic fixes. So a ping's pose is level
(roll = pitch = 0) with the ENU yaw of its heading, at its reference point's projected
position interpolated by time; its soundings go into the vehicle frame as (along, -across,
-depth). A flat seabed stays flat however the vessel rolled. Raw sonar data (XTF's R2Sonic
packets) give the soundings in the sonar's own frame instead, with the ping's roll and pitch
(roll positive port up, pitch positive bow up, as the files state them) put into its pose.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from bathyslam.crs import Georef
from bathyslam.errors import SurveyFormatError
from bathyslam.geometry import euler_to_matrix, make_poses
from bathyslam.survey import Survey, sounding_index

log = logging.getLogger(__name__)
FIX_SLACK_S = 2.0  # a ping this far outside the position records still takes the nearest fix


@dataclass(frozen=True)
class Swaths:
    """One file's pings, before georeferencing; arrays per ping (P,) or per sounding (N,)."""

    time_s: np.ndarray
    offsets: np.ndarray  # (P + 1,) soundings of ping k: offsets[k]:offsets[k + 1]
    along_m: np.ndarray
    across_m: np.ndarray  # starboard positive
    depth_m: np.ndarray  # positive down, from the reference point
    heading_deg: np.ndarray  # clockwise from north
    ref_up_m: np.ndarray  # height of the reference point above the water line
    fix_time_s: np.ndarray  # position records (time order not required)
    fix_lat_deg: np.ndarray
    fix_lon_deg: np.ndarray
    roll_deg: np.ndarray | None = None  # per ping; None: the soundings are levelled
    pitch_deg: np.ndarray | None = None


def swaths_to_survey(sw: Swaths, *, path, source: str, crs: str = "auto",
                     dropped: dict | None = None) -> Survey:
    """Georeference the swaths: sort pings by time, merge pings of one time (dual heads),
    interpolate each ping's position, project to the CRS and move to the local frame."""
    dropped = dict(dropped or {})
    if len(sw.time_s) == 0:
        raise SurveyFormatError(f"{path}: no depth pings")
    if len(sw.fix_time_s) == 0:
        raise SurveyFormatError(f"{path}: no position records")
    ok = np.isfinite(sw.fix_lat_deg) & np.isfinite(sw.fix_lon_deg) & np.isfinite(sw.fix_time_s)
    fo = np.argsort(sw.fix_time_s[ok], kind="stable")
    ft, flat, flon = sw.fix_time_s[ok][fo], sw.fix_lat_deg[ok][fo], sw.fix_lon_deg[ok][fo]
    if not len(ft):
        raise SurveyFormatError(f"{path}: no finite position record")
    georef = Georef.for_fixes(flat, flon, crs)
    fx, fy = georef.project(flat, flon)

    order = np.argsort(sw.time_s, kind="stable")
    if np.any(np.diff(order) < 0):
        log.warning("%s: pings are not in time order; sorted them", path)
    counts = np.diff(sw.offsets)[order]
    beam = sounding_index(sw.offsets[order], counts)
    t = sw.time_s[order]
    inside = (t >= ft[0] - FIX_SLACK_S) & (t <= ft[-1] + FIX_SLACK_S)
    dropped["outside_position_records"] = int((~inside).sum())
    keep_beam = np.repeat(inside, counts)
    beam, counts, order, t = beam[keep_beam], counts[inside], order[inside], t[inside]
    if not len(t):
        raise SurveyFormatError(f"{path}: no ping lies within the position records' time span")
    first = np.r_[True, np.diff(t) > 0]  # merge pings of one time stamp (e.g. two heads)
    group = np.cumsum(first) - 1
    counts = np.bincount(group, weights=counts).astype(np.int64)
    t, order = t[first], order[first]

    xyz = np.column_stack([sw.along_m[beam], -sw.across_m[beam], -sw.depth_m[beam]])
    finite = np.isfinite(xyz).all(axis=1)
    dropped["non_finite_soundings"] = int((~finite).sum())
    ping_of = np.repeat(np.arange(len(t)), counts)[finite]
    counts = np.bincount(ping_of, minlength=len(t))
    x, y = _interp(t, ft, fx), _interp(t, ft, fy)
    zero = np.zeros(len(t))
    roll = zero if sw.roll_deg is None else np.radians(sw.roll_deg[order])
    pitch = zero if sw.pitch_deg is None else -np.radians(sw.pitch_deg[order])  # y is port
    R = euler_to_matrix(roll, pitch, np.radians(90.0 - sw.heading_deg[order]))
    poses = make_poses(R, np.column_stack([x, y, sw.ref_up_m[order]]))
    meta = {"source": source, "dropped": dropped, "levelled_soundings": sw.roll_deg is None,
            **georef.meta((float(x[0]), float(y[0])))}
    return Survey(ping_time_s=t, soundings=xyz[finite],
                  ping_offsets=np.concatenate([[0], np.cumsum(counts)]).astype(np.int64),
                  provided_poses=poses, meta=meta)


def _interp(t: np.ndarray, ft: np.ndarray, fv: np.ndarray) -> np.ndarray:
    """Linear in time between fixes, and extrapolated with the first / last fixes' velocity
    for pings just outside them (within FIX_SLACK_S)."""
    out = np.interp(t, ft, fv)
    if len(ft) > 1:
        for end, (a, b) in ((t < ft[0], (0, 1)), (t > ft[-1], (-2, -1))):
            rate = (fv[b] - fv[a]) / max(ft[b] - ft[a], 1e-9)
            out[end] = fv[b if b == -1 else a] + rate * (t[end] - ft[b if b == -1 else a])
    return out

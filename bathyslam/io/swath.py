"""From the swaths of vendor files (GSF, Kongsberg .all / .kmall, XTF) to a `Survey`.

GSF and Kongsberg give each sounding attitude-compensated: along-track (forward),
across-track (starboard) and depth (down) in a level frame aligned with the heading, relative
to a reference point whose position comes in geographic fixes. So a ping's pose is level
(roll = pitch = 0) with the ENU yaw of its heading, at its reference point's projected
position interpolated by time; its soundings go into the vehicle frame as (along, -across,
-depth). A flat seabed stays flat however the vessel rolled. The heading is true, the
offsets are lengths on the ground: on the projected grid the yaw is the grid bearing (true
heading less the grid convergence) and plan offsets are scaled by the grid's point scale, so
the soundings land where a geodesic from the ping's own fix puts them. Raw sonar data (XTF's R2Sonic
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
from bathyslam.survey import Survey, Withheld, sounding_index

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
    flag: np.ndarray | None = None  # (N,) uint8: 0 good, else a code of WITHHELD_REASONS
    beam: np.ndarray | None = None  # (N,) beam numbers as the file gives them (else: place)


@dataclass(frozen=True)
class Selection:
    """Which swath pings and soundings a survey keeps, in the survey's order: pings sorted by
    time, those outside the position records dropped, pings of one time stamp (dual heads)
    merged, soundings that are not finite dropped, flagged ones set apart (withheld)."""

    ping: np.ndarray  # (P,) swath ping of each survey ping (the first of a merged time)
    counts: np.ndarray  # (P,) soundings of each survey ping
    source: np.ndarray  # (N,) swath sounding of each survey sounding
    withheld: np.ndarray  # (M,) swath sounding of each flagged one
    withheld_ping: np.ndarray  # (M,) its survey ping
    outside: int  # pings dropped outside the position records
    non_finite: int  # soundings dropped

    @classmethod
    def of(cls, sw: Swaths, fix_time_s: np.ndarray, path) -> Selection:
        _check_clock(path, sw)
        order = np.argsort(sw.time_s, kind="stable")
        if np.any(np.diff(order) < 0):
            log.warning("%s: pings are not in time order; sorted them", path)
        t = sw.time_s[order]
        inside = (t >= fix_time_s[0] - FIX_SLACK_S) & (t <= fix_time_s[-1] + FIX_SLACK_S)
        if not inside.any():
            raise SurveyFormatError(f"{path}: no ping lies within the position records' time span")
        order, t = order[inside], t[inside]
        counts = np.diff(sw.offsets)[order]
        source = sounding_index(sw.offsets[order], counts)
        first = np.r_[True, np.diff(t) > 0]
        ping_of = np.repeat(np.cumsum(first) - 1, counts)  # survey ping of each sounding
        finite = np.isfinite(sw.along_m[source]) & np.isfinite(sw.across_m[source]) \
            & np.isfinite(sw.depth_m[source])
        flagged = np.zeros(len(source), bool) if sw.flag is None else sw.flag[source] > 0
        flagged |= implausible_depth(sw.depth_m[source])
        good, held = finite & ~flagged, finite & flagged
        return cls(ping=order[first], counts=np.bincount(ping_of[good], minlength=int(first.sum())),
                   source=source[good], withheld=source[held], withheld_ping=ping_of[held],
                   outside=int((~inside).sum()), non_finite=int((~finite).sum()))


def swaths_to_survey(sw: Swaths, *, path, source: str, vertical_reference: str,
                     crs: str = "auto", dropped: dict | None = None) -> Survey:
    """Georeference the swaths (`Selection` of the pings), interpolate each ping's position,
    project it, turn its true heading into a grid bearing and its soundings' plan offsets
    into grid metres (`Georef.grid_factors`), and move to the local frame. Flagged soundings
    (`Swaths.flag`) go to the survey's `withheld`, placed the same way."""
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
    _check_speeds(path, ft, fx, fy)
    sel = Selection.of(sw, ft, path)
    t, ping = sw.time_s[sel.ping], sel.ping
    x, y = _interp(t, ft, fx), _interp(t, ft, fy)
    convergence, scale = georef.grid_factors(x, y)
    zero = np.zeros(len(t))
    roll = zero if sw.roll_deg is None else np.radians(sw.roll_deg[ping])
    pitch = zero if sw.pitch_deg is None else -np.radians(sw.pitch_deg[ping])  # y is port
    S = _grid_scaling(euler_to_matrix(roll, pitch, zero), scale)
    xyz = _vehicle(sw, sel.source, np.repeat(np.arange(len(t)), sel.counts), S)
    R = euler_to_matrix(roll, pitch, np.radians(90.0 - (sw.heading_deg[ping] - convergence)))
    poses = make_poses(R, np.column_stack([x, y, sw.ref_up_m[ping]]))
    beam = _beam_numbers(sw)
    withheld = None
    if len(sel.withheld):
        reason = np.zeros(len(sel.withheld), np.uint8) if sw.flag is None \
            else sw.flag[sel.withheld].copy()
        reason[implausible_depth(sw.depth_m[sel.withheld])] = IMPLAUSIBLE
        withheld = Withheld(ping=sel.withheld_ping.astype(np.int64),
                            soundings=_vehicle(sw, sel.withheld, sel.withheld_ping, S),
                            beam=beam[sel.withheld], reason=reason)
    dropped = {**(dropped or {}), "outside_position_records": sel.outside,
               "non_finite_soundings": sel.non_finite}
    meta = {"source": source, "dropped": dropped, "levelled_soundings": sw.roll_deg is None,
            "vertical_reference": vertical_reference,
            "grid_convergence_deg": [float(convergence.min()), float(convergence.max())],
            "grid_scale": [float(scale.min()), float(scale.max())],
            **georef.meta((float(x[0]), float(y[0])))}
    return Survey(ping_time_s=t, soundings=xyz,
                  ping_offsets=np.concatenate([[0], np.cumsum(sel.counts)]).astype(np.int64),
                  provided_poses=poses, beam=beam[sel.source], withheld=withheld, meta=meta)


MAX_GAP_S = 86_400.0  # a line file spans no day-long silence
DEPTH_RANGE_M = (-100.0, 12_000.0)  # below the sonar: the deepest sea is 11 km
IMPLAUSIBLE = 3  # WITHHELD_REASONS code of a depth outside DEPTH_RANGE_M


def implausible_depth(depth_m: np.ndarray) -> np.ndarray:
    """Soundings no seabed can give (NaN is not one: those are dropped as non-finite)."""
    with np.errstate(invalid="ignore"):
        return (depth_m < DEPTH_RANGE_M[0]) | (depth_m > DEPTH_RANGE_M[1])


def _check_clock(path, sw: Swaths) -> None:
    """One line when a ping comes twice (same time, same soundings: a file repeated inside
    itself; two heads share a time with other soundings) or the clock jumps by more than
    `MAX_GAP_S` (spliced or damaged times)."""
    t = sw.time_s
    if not np.isfinite(t).all():
        raise SurveyFormatError(f"{path}: ping {int(np.argmax(~np.isfinite(t)))} has no time")
    counts = np.diff(sw.offsets)
    first = np.full(len(t), np.nan)  # each ping's first depth (nan: none, never a repeat)
    first[counts > 0] = sw.depth_m[sw.offsets[:-1][counts > 0]]
    key = np.column_stack([t, counts, first])
    _, index, seen = np.unique(key, axis=0, return_index=True, return_counts=True)
    if (seen > 1).any():
        k = int(index[np.argmax(seen > 1)])
        raise SurveyFormatError(f"{path}: ping {k} (t = {t[k]:.3f} s) comes {int(seen.max())} "
                                "times with the same soundings: the file repeated inside itself?")
    step = np.diff(np.sort(t))
    gap = np.flatnonzero(step > MAX_GAP_S)
    if len(gap):
        raise SurveyFormatError(f"{path}: {step[gap[0]] / 86_400:,.1f} days without a ping: not "
                                "one line (spliced or damaged times)")


MAX_SPEED_MPS = 50.0  # no survey platform moves faster (100 knots); a fix beyond it is damaged
SPEED_BASELINE_S = 1.0  # speeds over fixes at least this far apart (burst fixes: 0.4 ms)


def _check_speeds(path, ft: np.ndarray, fx: np.ndarray, fy: np.ndarray) -> None:
    """One line naming the first fix whose position implies a platform faster than
    `MAX_SPEED_MPS` (a damaged or mistyped fix would otherwise size every grid)."""
    j = np.searchsorted(ft, ft + SPEED_BASELINE_S)
    i = np.flatnonzero(j < len(ft))
    if not len(i):
        return
    speed = np.hypot(fx[j[i]] - fx[i], fy[j[i]] - fy[i]) / (ft[j[i]] - ft[i])
    fast = np.flatnonzero(speed > MAX_SPEED_MPS)
    if len(fast):
        k = i[fast[0]]
        raise SurveyFormatError(f"{path}: the position at t = {ft[k]:.3f} s and the one "
                                f"{ft[j[k]] - ft[k]:.2f} s later are "
                                f"{speed[fast[0]] * (ft[j[k]] - ft[k]):,.0f} m "
                                f"apart ({speed[fast[0]]:,.0f} m/s): a damaged fix")


def _beam_numbers(sw: Swaths) -> np.ndarray:
    """Each swath sounding's beam number: the file's own, or its place in its ping."""
    if sw.beam is not None:
        return sw.beam.astype(np.int32)
    counts = np.diff(sw.offsets)
    return (np.arange(int(sw.offsets[-1])) - np.repeat(sw.offsets[:-1], counts)).astype(np.int32)


def _grid_scaling(level: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """Per ping, level^T diag(k, k, 1) level: the vehicle-frame map that scales a sounding's
    level plan offset by the ping's grid scale k (for levelled soundings: x and y times k)."""
    return np.einsum("pji,pj,pjk->pik", level,
                     np.column_stack([scale, scale, np.ones_like(scale)]), level)


def _vehicle(sw: Swaths, rows: np.ndarray, ping: np.ndarray, S: np.ndarray) -> np.ndarray:
    """Vehicle-frame (along, -across, -depth) of swath soundings `rows` of survey pings
    `ping`, grid-scaled by their ping's map in `S` (levelled: x and y times its k, in place)."""
    xyz = np.column_stack([sw.along_m[rows], -sw.across_m[rows], -sw.depth_m[rows]])
    if sw.roll_deg is None:
        xyz[:, :2] *= S[ping, 0, 0][:, None]
        return xyz
    return np.einsum("nij,nj->ni", S[ping], xyz)


VELOCITY_BASELINE_S = 1.0  # extrapolation's velocity spans at least this: burst fixes 0.4 ms apart


def _interp(t: np.ndarray, ft: np.ndarray, fv: np.ndarray) -> np.ndarray:
    """Linear in time between fixes, and extrapolated for pings just outside them (within
    FIX_SLACK_S) with the velocity over the first / last `VELOCITY_BASELINE_S` of fixes."""
    out = np.interp(t, ft, fv)
    if len(ft) > 1:
        a = min(int(np.searchsorted(ft, ft[0] + VELOCITY_BASELINE_S)), len(ft) - 1)
        b = max(int(np.searchsorted(ft, ft[-1] - VELOCITY_BASELINE_S, side="right")) - 1, 0)
        for end, (i, j, at) in ((t < ft[0], (0, a, 0)), (t > ft[-1], (b, -1, -1))):
            span = ft[j] - ft[i]
            rate = (fv[j] - fv[i]) / span if span > 0 else 0.0
            out[end] = fv[at] + rate * (t[end] - ft[at])
    return out

"""Kongsberg .all (and the EM300-era raw files, MB-System format 56): a vectorised reader.

Datagrams are `length, STX, type, model, date, time, counter, serial, body, ETX, checksum`,
little- or big-endian by the system's era (detected from the first datagram); the checksum of
every datagram read is verified. Depths come
from XYZ 88 (`X`, float32 metres) or the older depth datagram (`D`, scaled integers); both
are levelled and heading-aligned (x forward, y starboard, z down from the transmit
transducer), so pings get level poses (see `io/swath.py`). Positions come from `P`
datagrams (of the active system, bit 7 of the descriptor, when the file has several).
Measured against themachinethatgoesping, which reads the little-endian file but
refuses the big-endian one (docs/formats.md).
"""

from __future__ import annotations

import calendar
import mmap
from pathlib import Path

import numpy as np

from bathyslam.errors import SurveyFormatError
from bathyslam.io.swath import Swaths, swaths_to_survey
from bathyslam.survey import Survey

STX, ETX = 0x02, 0x03
_HEADER = [("length", "u4"), ("stx", "u1"), ("type", "u1"), ("model", "u2"), ("date", "u4"),
           ("time_ms", "u4"), ("counter", "u2"), ("serial", "u2")]
_XYZ_BEAM = [("z", "f4"), ("y", "f4"), ("x", "f4"), ("window", "u2"), ("quality", "u1"),
             ("incidence", "i1"), ("detection", "u1"), ("cleaning", "i1"), ("reflectivity", "i2")]
_MAX_BEAMS = 4096
DECODED = {"X": 20, "D": 12, "P": 17}  # datagrams read (checksums verified): header bytes


def read_kongsberg_all(path: str | Path, crs: str = "auto") -> Survey:
    """Read a .all file (either byte order) into a Survey with levelled soundings."""
    path = Path(path)
    try:
        if path.stat().st_size < 24:
            raise SurveyFormatError(f"{path}: empty or too short for a Kongsberg .all file")
        with open(path, "rb") as fh:  # mapped: pages in what is read, not the whole file
            raw = np.frombuffer(mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ), np.uint8)
    except OSError as err:
        raise SurveyFormatError(f"{path}: cannot read ({err.strerror})") from None
    e = _byte_order(path, raw)
    header = np.dtype([(n, e + t) for n, t in _HEADER])
    pings, fixes = [], []
    offset = 0
    while offset + 4 <= raw.size:
        length = int(raw[offset:offset + 4].view(e + "u4")[0])
        end = offset + 4 + length
        if length < 19 or end > raw.size:
            raise SurveyFormatError(f"{path}: datagram at byte {offset} runs past the end of the "
                                    f"file ({length} bytes; truncated?)")
        h = raw[offset:offset + 20].view(header)[0]
        if h["stx"] != STX or raw[end - 3] != ETX:
            raise SurveyFormatError(f"{path}: byte {offset}: not a Kongsberg datagram (no STX/ETX)")
        body = raw[offset + 20:end - 3]
        kind = chr(int(h["type"]))
        if kind in DECODED:
            _check_sum(path, offset, e, raw, end)
            if body.size < DECODED[kind]:
                raise SurveyFormatError(f"{path}: byte {offset}: '{kind}' datagram of "
                                        f"{body.size} bytes, shorter than its {DECODED[kind]}-byte "
                                        "header: damaged")
        t = _time(path, offset, int(h["date"]), int(h["time_ms"]))
        if kind == "X":
            pings.append(_xyz88(path, offset, e, body, t))
        elif kind == "D":
            pings.append(_depth(path, offset, e, body, t, int(h["model"])))
        elif kind == "P":
            lat, lon = body[:8].view(e + "i4")
            fixes.append((t, lat / 2e7, lon / 1e7, int(body[16])))
        offset = end
    if not pings:
        raise SurveyFormatError(f"{path}: no depth datagrams (XYZ 88 'X' or depth 'D')")
    counts = np.array([len(p[1]) for p in pings])
    beams = np.concatenate([p[1] for p in pings]) if pings else np.zeros((0, 3))
    fix = np.array(fixes).reshape(-1, 4)
    active = (fix[:, 3].astype(np.int64) & 0x80) != 0  # bit 7: the system used in real time
    if active.any():
        fix = fix[active]
    sw = Swaths(time_s=np.array([p[0] for p in pings]),
                offsets=np.concatenate([[0], np.cumsum(counts)]).astype(np.int64),
                along_m=beams[:, 0], across_m=beams[:, 1], depth_m=beams[:, 2],
                heading_deg=np.array([p[2] for p in pings]),
                ref_up_m=np.array([-p[3] for p in pings]),
                fix_time_s=fix[:, 0], fix_lat_deg=fix[:, 1], fix_lon_deg=fix[:, 2],
                flag=np.concatenate([p[4] for p in pings]),
                beam=np.concatenate([p[6] for p in pings]))
    order = {"<": "little-endian", ">": "big-endian"}[e]
    survey = swaths_to_survey(sw, path=path, source=f"kongsberg_all {path.name}", crs=crs,
                              vertical_reference="water line (transducer depth added; no tide)")
    survey.meta.update(byte_order=order, depth_datagrams=len(pings),
                       datagrams="XYZ 88" if pings[0][5] else "depth (D)")
    return survey


def _check_sum(path: Path, offset: int, e: str, raw: np.ndarray, end: int) -> None:
    """The datagram's 16-bit checksum (the sum of the bytes between STX and ETX) against its
    bytes: flipped bytes otherwise read as depths of kilometres. Checked on the datagrams
    read (installation and text datagrams of EM300-era files carry blanks there)."""
    stated = int(raw[end - 2:end].view(e + "u2")[0])
    actual = int(raw[offset + 5:end - 3].sum(dtype=np.uint64)) & 0xFFFF
    if stated != actual:
        raise SurveyFormatError(f"{path}: byte {offset}: '{chr(int(raw[offset + 5]))}' datagram "
                                f"checksum {stated:#06x} does not match its bytes "
                                f"({actual:#06x}): damaged")


def _byte_order(path: Path, raw: np.ndarray) -> str:
    """'<' or '>': the order in which the first datagram's length lands on its ETX."""
    for e in ("<", ">"):
        length = int(raw[:4].view(e + "u4")[0])
        if raw[4] == STX and 19 <= length <= raw.size - 4 and raw[4 + length - 3] == ETX:
            return e
    raise SurveyFormatError(f"{path}: not a Kongsberg .all file (first datagram has no STX/ETX "
                            "in either byte order)")


def _time(path: Path, offset: int, date: int, ms: int) -> float:
    """POSIX seconds of a datagram's date (YYYYMMDD) and milliseconds since midnight."""
    y, m, d = date // 10000, date // 100 % 100, date % 100
    if not (1980 <= y <= 2100 and 1 <= m <= 12 and 1 <= d <= 31) or ms >= 86_400_000:
        raise SurveyFormatError(f"{path}: byte {offset}: bad datagram time {date} {ms} ms")
    return calendar.timegm((y, m, d, 0, 0, 0)) + ms / 1000.0


def _beams(path: Path, offset: int, body: np.ndarray, start: int, n: int, size: int) -> np.ndarray:
    if n > _MAX_BEAMS or start + n * size > body.size:
        raise SurveyFormatError(f"{path}: byte {offset}: {n} beams do not fit the datagram")
    return body[start:start + n * size]


def _xyz88(path: Path, offset: int, e: str, body: np.ndarray, t: float):
    """XYZ 88: heading, transducer depth and float32 (x, y, z) per beam, invalid ones flagged."""
    heading = body[0:2].view(e + "u2")[0] / 100.0
    tx_depth = float(body[4:8].view(e + "f4")[0])
    n = int(body[8:10].view(e + "u2")[0])
    beams = _beams(path, offset, body, 20, n, 20).view(np.dtype([(k, e + v) for k, v in _XYZ_BEAM]))
    invalid = ((beams["detection"] & 0x80) != 0).astype(np.uint8)  # WITHHELD_REASONS[1]
    xyz = np.column_stack([beams["x"], beams["y"], beams["z"]]).astype(np.float64)
    return t, xyz, float(heading), tx_depth, invalid, True, np.arange(n)


def _depth(path: Path, offset: int, e: str, body: np.ndarray, t: float, model: int):
    """Depth datagram: scaled int16 (uint16 depth on EM120/EM300) per beam."""
    heading = body[0:2].view(e + "u2")[0] / 100.0
    tx_depth_cm = int(body[4:6].view(e + "u2")[0])
    n = int(body[7])
    z_res, xy_res = body[8] / 100.0, body[9] / 100.0
    zt = "u2" if model in (120, 300) else "i2"
    dtype = np.dtype([("z", e + zt), ("y", e + "i2"), ("x", e + "i2"), ("depression", e + "i2"),
                      ("azimuth", e + "u2"), ("range", e + "u2"), ("quality", "u1"),
                      ("window", "u1"), ("reflectivity", "i1"), ("beam", "u1")])
    beams = _beams(path, offset, body, 12, n, 16).view(dtype)
    multiplier = int(body[12 + n * 16:13 + n * 16].view("i1")[0]) if body.size > 12 + n * 16 else 0
    xyz = np.column_stack([beams["x"] * xy_res, beams["y"] * xy_res, beams["z"] * z_res])
    depth = tx_depth_cm / 100.0 + 655.36 * multiplier
    return t, xyz.astype(np.float64), float(heading), depth, np.zeros(n, np.uint8), False, \
        beams["beam"].astype(np.int32)

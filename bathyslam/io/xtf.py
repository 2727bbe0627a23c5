"""XTF with R2Sonic bathymetry (QINSy packet type 65, `BTH0`): XTF framing, navigation and
attitude through `pyxtf` (extra `formats`), the big-endian BTH0 sections decoded here.

A BTH0 ping holds, per bathy point, the two-way travel time (R0) and the beam angle across
the array (A0 equi-angle or A2 stepped; negative to port, radians), with the sound speed and
the array's mount tilt in its header (H0). The soundings are placed in the sonar frame
(range r at angle a: across r sin a to starboard, depth r cos a) and the ping takes the roll,
pitch and heading of the attitude records and the position of the navigation records, both
interpolated to its time. The navigation's sub-second field counts 0.1 ms (9080 beside the
attitude's 908 ms), whatever its name says. pyxtf has no decoder for packet 65 (it returns
the raw bytes).
"""

from __future__ import annotations

import calendar
import math
import mmap
import struct
import warnings
from pathlib import Path

import numpy as np

from bathyslam.errors import SurveyFormatError
from bathyslam.extras import require
from bathyslam.io.swath import Swaths, swaths_to_survey
from bathyslam.survey import Survey

R2SONIC_BATHY = 65
_H0 = struct.Struct(">12s12sIIIfffffffffHhfffffffIHH")


def read_xtf(path: str | Path, crs: str = "auto") -> Survey:
    """Read the R2Sonic bathymetry of an XTF file into a Survey (unlevelled soundings)."""
    path = Path(path)
    pyxtf = require("pyxtf", "reading XTF")
    if not path.is_file() or path.stat().st_size == 0:
        raise SurveyFormatError(f"{path}: {'empty file' if path.is_file() else 'file not found'}")
    framed = count_packets(path)  # first: pyxtf stops quietly at a packet it cannot decode
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # pyxtf warns for every packet type it cannot decode
            _, packets = pyxtf.xtf_read(str(path))
    except Exception as err:  # pyxtf raises many types on a damaged file
        raise SurveyFormatError(f"{path}: not a readable XTF file ({type(err).__name__})") from None
    read = sum(len(v) for v in packets.values())
    if read != framed:
        raise SurveyFormatError(f"{path}: pyxtf read {read} of the file's {framed} packets: "
                                "a damaged packet")
    kinds = {int(k): v for k, v in packets.items()}
    pings = [_bth0(path, k, p.data) for k, p in enumerate(kinds.get(R2SONIC_BATHY, []))]
    if not pings:
        raise SurveyFormatError(f"{path}: no R2Sonic bathymetry packets (type {R2SONIC_BATHY})")
    nav = kinds.get(int(pyxtf.XTFHeaderType.pos_raw_navigation), [])
    att = kinds.get(int(pyxtf.XTFHeaderType.attitude), [])
    if not att:
        raise SurveyFormatError(f"{path}: no attitude records; the pings cannot be levelled")
    nav_t = np.array([_posix(n, n.Microsecond * 1e-4) for n in nav])  # 0.1 ms units, not us
    att_t = np.array([_posix(a, a.Millisecond * 1e-3) for a in att])
    t = np.array([p[0] for p in pings])
    order = np.argsort(att_t, kind="stable")
    att_t = att_t[order]

    def attitude(name: str, unwrap: bool = False) -> np.ndarray:
        v = np.array([getattr(a, name) for a in att], dtype=np.float64)[order]
        v = np.degrees(np.unwrap(np.radians(v))) if unwrap else v
        return np.interp(t, att_t, v)

    counts = np.array([len(p[1]) for p in pings], dtype=np.int64)
    rng = np.concatenate([p[1] for p in pings])
    angle = np.concatenate([p[2] for p in pings])
    sw = Swaths(time_s=t, offsets=np.concatenate([[0], np.cumsum(counts)]),
                along_m=np.zeros(len(rng)), across_m=rng * np.sin(angle),
                depth_m=rng * np.cos(angle), heading_deg=attitude("Heading", unwrap=True) % 360.0,
                ref_up_m=np.zeros(len(t)), fix_time_s=nav_t,
                fix_lat_deg=np.array([n.RawYcoordinate for n in nav], dtype=np.float64),
                fix_lon_deg=np.array([n.RawXcoordinate for n in nav], dtype=np.float64),
                roll_deg=attitude("Roll"), pitch_deg=attitude("Pitch"))
    survey = swaths_to_survey(sw, path=path, source=f"xtf {path.name}", crs=crs,
                              vertical_reference="sonar head (no draft, heave or tide)")
    survey.meta["depth_datagrams"] = len(pings)
    return survey


XTF_MAGIC = b"\xce\xfa"  # 0xFACE, little-endian, opens every packet


def count_packets(path: Path) -> int:
    """Packets in an XTF file by its framing (after the file header, 1024 bytes with 1024
    more for each 8 channels past 6; each packet: magic 0xFACE ... NumBytesThisRecord); one
    line naming the byte where the framing breaks or runs past the end."""
    with open(path, "rb") as fh, mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ) as raw:
        if len(raw) < 1024:
            raise SurveyFormatError(f"{path}: {len(raw)} bytes, shorter than an XTF file header")
        channels = int.from_bytes(raw[166:168], "little") + int.from_bytes(raw[168:170], "little")
        offset, n = 1024 * (1 + max(0, math.ceil((channels - 6) / 8))), 0
        while offset < len(raw):
            if raw[offset:offset + 2] != XTF_MAGIC or offset + 14 > len(raw):
                raise SurveyFormatError(f"{path}: byte {offset}: not an XTF packet (no 0xFACE "
                                        "magic): damaged or truncated")
            size = int.from_bytes(raw[offset + 10:offset + 14], "little")
            if size < 14 or offset + size > len(raw):
                raise SurveyFormatError(f"{path}: byte {offset}: a packet of {size} bytes runs "
                                        f"past the end of the file ({len(raw) - offset} left): "
                                        "truncated")
            offset += size
            n += 1
    return n


def _posix(record, fraction_s: float) -> float:
    try:
        return calendar.timegm((record.Year, record.Month, record.Day, record.Hour,
                                record.Minute, record.Second)) + fraction_s
    except (ValueError, OverflowError, TypeError):
        raise SurveyFormatError(f"record time {record.Year}-{record.Month}-{record.Day} is not a "
                                "date") from None


def _bth0(path: Path, k: int, data: bytes) -> tuple[float, np.ndarray, np.ndarray]:
    """(time, range m, beam angle rad) of one BTH0 packet; points without a range dropped."""
    start = data.find(b"BTH0")
    if start < 0 or start + 12 > len(data):
        raise SurveyFormatError(f"{path}: R2Sonic packet {k}: no BTH0 data")
    _, size, _ = struct.unpack_from(">4sII", data, start)
    end = start + size
    if end > len(data):
        raise SurveyFormatError(f"{path}: R2Sonic packet {k}: BTH0 of {size} bytes is truncated")
    sections, offset = {}, start + 12
    while offset + 4 <= end:
        name, length = struct.unpack_from(">2sH", data, offset)
        if length < 4 or offset + length > end:
            raise SurveyFormatError(f"{path}: R2Sonic packet {k}: section {name!r} of {length} "
                                    "bytes does not fit")
        sections[name] = data[offset + 4:offset + length]
        offset += length
    if b"H0" not in sections or b"R0" not in sections:
        raise SurveyFormatError(f"{path}: R2Sonic packet {k}: no H0 or R0 section")
    if len(sections[b"H0"]) < _H0.size:
        raise SurveyFormatError(f"{path}: R2Sonic packet {k}: H0 section too short")
    h0 = _H0.unpack_from(sections[b"H0"])
    seconds, nanos, sound_speed, tilt, n = h0[2], h0[3], h0[6], h0[22], h0[25]
    r0 = sections[b"R0"]
    if len(r0) < 4 + 2 * n:
        raise SurveyFormatError(f"{path}: R2Sonic packet {k}: R0 holds fewer than {n} ranges")
    twtt = np.frombuffer(r0, ">u2", n, 4) * struct.unpack_from(">f", r0)[0]
    if b"A2" in sections and len(sections[b"A2"]) >= 32 + 2 * n:
        a2 = sections[b"A2"]
        first, scale = struct.unpack_from(">ff", a2)
        steps = np.frombuffer(a2, ">u2", n, 32).astype(np.int64)
        angle = first + np.cumsum(steps) * scale
    elif b"A0" in sections and len(sections[b"A0"]) >= 8:
        first, last = struct.unpack_from(">ff", sections[b"A0"])
        angle = np.linspace(first, last, n)
    else:
        raise SurveyFormatError(f"{path}: R2Sonic packet {k}: no beam angles (A0 / A2)")
    rng = twtt * sound_speed / 2.0
    keep = rng > 0
    return seconds + nanos * 1e-9, rng[keep], (angle + tilt)[keep]

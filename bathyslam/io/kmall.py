"""Kongsberg .kmall: a strict datagram index of our own, MRZ ping headers decoded by
`pykmall` (the KMALL module; extra `formats`), the soundings read in one vectorised step.

Each MRZ ping carries the reference point's position and heading at the ping time (Kongsberg
interpolates them from its position and attitude sensors) and soundings levelled in the
surface coordinate system relative to the reference point (x forward, y starboard, z down);
the reference point is `z_waterLevelReRefPoint_m` above the water line. Main detections
(detectionType 0) are the survey's soundings; extra and rejected ones are withheld (in the
LAZ, in no grid). pykmall's own index skips
damaged bytes silently, so the index here refuses them with the byte offset instead; its
per-sounding struct loop read 31,000 soundings/s, the vectorised read here is far faster.
"""

from __future__ import annotations

import mmap
import struct
from pathlib import Path

import numpy as np

from bathyslam.errors import SurveyFormatError
from bathyslam.extras import require
from bathyslam.io.swath import Swaths, swaths_to_survey
from bathyslam.survey import Survey

_HEADER = struct.Struct("<I4sBBHII")
# EMdgmMRZ_sounding: the fields used, at their byte offsets (the record is numBytesPerSounding)
_SOUNDING = {"names": ["detectionType", "z", "y", "x"], "formats": ["u1", "<f4", "<f4", "<f4"],
             "offsets": [3, 96, 100, 104]}


def index_kmall(path: Path, data) -> list[tuple[bytes, int, float]]:
    """(type, byte offset, time) of every datagram; a length that does not close on its own
    trailing copy is an error naming the offset."""
    out, offset = [], 0
    while offset < len(data):
        if offset + _HEADER.size > len(data):
            raise SurveyFormatError(f"{path}: byte {offset}: truncated datagram header")
        size, kind, _, _, _, sec, nsec = _HEADER.unpack_from(data, offset)
        end = offset + size
        if size < _HEADER.size + 4 or end > len(data) or not kind.startswith(b"#"):
            raise SurveyFormatError(f"{path}: byte {offset}: not a KMALL datagram or truncated "
                                    f"({size} bytes, {len(data) - offset} left)")
        if struct.unpack_from("<I", data, end - 4)[0] != size:
            raise SurveyFormatError(f"{path}: byte {offset}: datagram length does not match its "
                                    "trailing copy (corrupt)")
        out.append((kind, offset, sec + nsec * 1e-9))
        offset = end
    return out


def read_kmall(path: str | Path, crs: str = "auto") -> Survey:
    """Read the MRZ pings of a .kmall file into a Survey with levelled soundings."""
    path = Path(path)
    kmall = require("KMALL.kmall", "reading .kmall")
    try:
        if path.stat().st_size == 0:
            raise SurveyFormatError(f"{path}: empty file")
        with open(path, "rb") as fh, mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ) as data:
            mrz = [(o, t) for kind, o, t in index_kmall(path, data) if kind == b"#MRZ"]
    except OSError as err:
        raise SurveyFormatError(f"{path}: cannot read ({err.strerror})") from None
    reader = kmall.kmall(str(path))
    reader.OpenFiletoRead()
    times, lats, lons, heads, ups, beams, flags = [], [], [], [], [], [], []
    try:
        for offset, t in mrz:
            reader.FID.seek(offset)
            info, soundings = _mrz(reader)
            flags.append(np.where(soundings["detectionType"] == 0, 0, 2).astype(np.uint8))
            beams.append(np.column_stack([soundings[a].astype(np.float64) for a in "xyz"]))
            times.append(t)
            lats.append(info["latitude_deg"])
            lons.append(info["longitude_deg"])
            heads.append(info["headingVessel_deg"])
            ups.append(info["z_waterLevelReRefPoint_m"])
    except (struct.error, KeyError, ValueError, IndexError) as err:
        raise SurveyFormatError(f"{path}: byte {offset}: MRZ datagram cannot be decoded "
                                f"({type(err).__name__})") from None
    finally:
        reader.closeFile()
    counts = np.array([len(b) for b in beams], dtype=np.int64)
    xyz = np.concatenate(beams) if beams else np.zeros((0, 3))
    t = np.array(times)
    sw = Swaths(time_s=t, offsets=np.concatenate([[0], np.cumsum(counts)]),
                along_m=xyz[:, 0], across_m=xyz[:, 1], depth_m=xyz[:, 2],
                heading_deg=np.array(heads, np.float64), ref_up_m=np.array(ups, np.float64),
                fix_time_s=t, fix_lat_deg=np.array(lats, np.float64),
                fix_lon_deg=np.array(lons, np.float64),
                flag=np.concatenate(flags) if flags else np.zeros(0, np.uint8))
    survey = swaths_to_survey(sw, path=path, source=f"kmall {path.name}", crs=crs,
                              vertical_reference="water level (MRZ z re the water level; no tide)")
    survey.meta["depth_datagrams"] = len(mrz)
    return survey


def _mrz(reader) -> tuple[dict, np.ndarray]:
    """pingInfo and the soundings (detection type, x, y, z) of the MRZ datagram at the
    reader's position: headers through pykmall, the soundings in one np.frombuffer."""
    reader.read_EMdgmHeader()
    reader.read_EMdgmMpartition()
    reader.read_EMdgmMbody()
    info = reader.read_EMdgmMRZ_pingInfo()
    for _ in range(info["numTxSectors"]):
        reader.read_EMdgmMRZ_txSectorInfo()
    rx = reader.read_EMdgmMRZ_rxInfo()
    for _ in range(rx["numExtraDetectionClasses"]):
        reader.read_EMdgmMRZ_extraDetClassInfo()
    n = rx["numSoundingsMaxMain"] + rx["numExtraDetections"]
    size = rx["numBytesPerSounding"]
    if size < 108:
        raise ValueError(f"{size}-byte soundings")
    raw = reader.FID.read(n * size)
    if len(raw) != n * size:
        raise ValueError("soundings run past the end")
    return info, np.frombuffer(raw, np.dtype({**_SOUNDING, "itemsize": size}), n)

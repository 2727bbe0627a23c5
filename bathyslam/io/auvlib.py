"""auvlib `.cereal` archives of `std::vector<std_data::mbes_ping>` (the Antarctica dataset).

Layout (cereal binary, little-endian): uint64 ping count, then per ping: uint32 id,
uint64 n + n bytes time string, int64 time stamp (ms), float64 heading, heave, pitch, roll,
uint8 first_in_file, pos (int32 rows = 3, int32 cols = 1, 3 x float64), uint64 m beams of
(int32 3, int32 1, 3 x float64) in the world frame, uint64 k + k float64 back scatter.

Reading walks the small per-ping headers with `struct` and takes every beam block as a numpy
view over a memory map, so the cost is a few microseconds per ping plus one copy of the
soundings. Beams are turned into vehicle-frame soundings with the ping's own pose, and the
file's poses become the survey's provided (dead-reckoned) navigation.
"""

from __future__ import annotations

import logging
import math
import mmap
import struct
from pathlib import Path

import numpy as np

from bathyslam.errors import SurveyFormatError
from bathyslam.geometry import (euler_to_matrix, make_poses, matrix_to_euler,
                                world_to_vehicle_inplace)
from bathyslam.outputs import atomic_path
from bathyslam.survey import Survey

log = logging.getLogger(__name__)

MAX_BEAMS = 100_000  # per ping; real MBES have at most a few thousand
MAX_STRING = 4096
_HEAD_A = struct.Struct("<IQ")  # id, time string length
# stamp, heading, heave, pitch, roll, first, rows, cols, pos, m
_HEAD_B = struct.Struct("<qddddBii3dQ")
_COUNT = struct.Struct("<Q")
BEAM = np.dtype([("rows", "<i4"), ("cols", "<i4"), ("xyz", "<f8", (3,))])
# the same bytes with rows and cols read as one int64, which a 3x1 beam has as 3 + 1 << 32
_BEAM_PACKED = np.dtype([("shape", "<i8"), ("xyz", "<f8", (3,))])
_SHAPE_3X1 = 3 + (1 << 32)


def _release(buf, start: int, stop: int) -> int:
    """Drop the pages of buf[start:stop] from memory (a read-only map re-reads them if
    needed), so reading a file far larger than its soundings keeps RSS near their size.
    Returns the new page-aligned start."""
    start -= start % mmap.PAGESIZE
    stop -= stop % mmap.PAGESIZE
    if stop > start and hasattr(buf, "madvise"):
        buf.madvise(mmap.MADV_DONTNEED, start, stop - start)
        return stop
    return start


class _Reader:
    """Bounds-checked cursor over the archive bytes; errors name file, ping and offset."""

    def __init__(self, path: Path, buf) -> None:
        self.path, self.buf, self.pos, self.ping = path, buf, 0, None

    def fail(self, problem: str, offset: int | None = None) -> SurveyFormatError:
        where = f"ping {self.ping}, " if self.ping is not None else ""
        return SurveyFormatError(f"{self.path}: {where}byte offset "
                                 f"{self.pos if offset is None else offset}: {problem}")

    def need(self, n: int, what: str) -> None:
        if self.pos + n > len(self.buf):
            raise self.fail(f"file ends inside {what} (truncated: needs {n} bytes, "
                            f"{len(self.buf) - self.pos} left)")

    def unpack(self, fmt: struct.Struct, what: str) -> tuple:
        self.need(fmt.size, what)
        out = fmt.unpack_from(self.buf, self.pos)
        self.pos += fmt.size
        return out

    def count(self, limit: int, what: str, item_size: int) -> int:
        at = self.pos
        (n,) = self.unpack(_COUNT, f"{what} count")
        if n > limit:
            raise self.fail(f"{what} count {n} exceeds the sane bound {limit}", at)
        self.need(n * item_size, f"{n} {what}")
        return n


def read_auvlib(path: str | Path) -> Survey:
    """Read a .cereal archive into a Survey (vehicle-frame soundings, provided poses)."""
    path = Path(path)
    if not path.exists():
        raise SurveyFormatError(f"{path}: file not found")
    size = path.stat().st_size
    if size == 0:
        raise SurveyFormatError(f"{path}: empty file")
    with open(path, "rb") as fh, mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ) as mm:
        return _parse(path, mm)


def _parse(path: Path, buf) -> Survey:
    r = _Reader(path, buf)
    (n_pings,) = r.unpack(_COUNT, "ping count")
    min_ping_bytes = _HEAD_A.size + _HEAD_B.size + _COUNT.size
    if n_pings * min_ping_bytes > len(buf) - r.pos:
        raise r.fail(f"ping count {n_pings} cannot fit in {len(buf)} bytes", 0)
    stamps = np.empty(n_pings, dtype=np.int64)
    attitude = np.empty((n_pings, 3))  # roll, pitch, heading
    positions = np.empty((n_pings, 3))
    beam_at = np.empty(n_pings, dtype=np.int64)
    beam_n = np.empty(n_pings, dtype=np.int64)
    released = 0
    for k in range(n_pings):
        r.ping = k
        if k % 4096 == 0:
            released = _release(buf, released, r.pos)
        _, n_str = r.unpack(_HEAD_A, "ping header")
        if n_str > MAX_STRING:
            raise r.fail(f"time string length {n_str} exceeds {MAX_STRING}", r.pos - 8)
        r.need(n_str, "time string")
        r.pos += n_str
        head_at = r.pos
        stamp, heading, _, pitch, roll, _, rows, cols, x, y, z, m = r.unpack(_HEAD_B, "ping header")
        if (rows, cols) != (3, 1):
            raise r.fail(f"pos_ is not a 3x1 vector (rows={rows}, cols={cols})", head_at + 41)
        if m > MAX_BEAMS:
            raise r.fail(f"beam count {m} exceeds the sane bound {MAX_BEAMS}", r.pos - 8)
        r.need(m * BEAM.itemsize, f"{m} beams")
        stamps[k], attitude[k], positions[k] = stamp, (roll, pitch, heading), (x, y, z)
        if not all(map(math.isfinite, (roll, pitch, heading, x, y, z))):
            raise r.fail("pose (position or attitude) is NaN or infinite", head_at)
        beam_at[k], beam_n[k] = r.pos, m
        r.pos += m * BEAM.itemsize
        n_bs = r.count(MAX_BEAMS, "back scatter", 8)
        r.pos += n_bs * 8
    r.ping = None
    _release(buf, released, r.pos)
    if r.pos != len(buf):
        raise r.fail(f"{len(buf) - r.pos} unexpected bytes after the last ping")
    world, offsets, bad_shape = _gather_beams(buf, beam_at, beam_n)
    if bad_shape is not None:
        k = int(np.searchsorted(offsets, bad_shape, side="right") - 1)
        raise SurveyFormatError(f"{path}: ping {k}, byte offset "
                                f"{beam_at[k] + (bad_shape - offsets[k]) * BEAM.itemsize}: "
                                "beam is not a 3x1 vector")
    return _to_survey(path, stamps, attitude, positions, world, offsets)


def _gather_beams(buf, beam_at: np.ndarray, beam_n: np.ndarray):
    """Copy every ping's beam block (views over `buf`) into one (N, 3) array."""
    offsets = np.concatenate([[0], np.cumsum(beam_n)]).astype(np.int64)
    world = np.empty((int(offsets[-1]), 3))
    bad = None
    released = 0
    for n, k in enumerate(np.flatnonzero(beam_n)):
        block = np.frombuffer(buf, dtype=_BEAM_PACKED, count=int(beam_n[k]),
                              offset=int(beam_at[k]))
        world[offsets[k]:offsets[k + 1]] = block["xyz"]
        if bad is None and (block["shape"] != _SHAPE_3X1).any():
            bad = int(offsets[k] + np.argmax(block["shape"] != _SHAPE_3X1))
        del block
        if n % 1024 == 1023:
            released = _release(buf, released, int(beam_at[k]))
    return world, offsets, bad


def _to_survey(path: Path, stamps, attitude, positions, world, offsets) -> Survey:
    """Order pings by time, drop non-finite beams, express soundings in the vehicle frame."""
    dropped = {"non_finite_soundings": 0, "duplicate_pings": 0}
    order = np.argsort(stamps, kind="stable")
    if np.any(np.diff(order) < 0):
        log.warning("%s: ping time stamps are not in order; sorted them", path)
    stamps, attitude, positions = stamps[order], attitude[order], positions[order]
    counts = np.diff(offsets)[order]
    starts = offsets[:-1][order]
    # duplicated time stamps: identical pings are dropped, disagreeing ones are an error
    dup = np.flatnonzero(np.diff(stamps) == 0) + 1
    keep = np.ones(len(stamps), dtype=bool)
    for k in dup:
        a, b = k - 1, k
        same = (np.array_equal(attitude[a], attitude[b])
                and np.array_equal(positions[a], positions[b])
                and counts[a] == counts[b]
                and np.array_equal(world[starts[a]:starts[a] + counts[a]],
                                   world[starts[b]:starts[b] + counts[b]]))
        if not same:
            raise SurveyFormatError(f"{path}: pings {order[a]} and {order[b]} share the time stamp "
                                    f"{stamps[a]} ms but differ")
        keep[b] = False
    dropped["duplicate_pings"] = int((~keep).sum())
    stamps, attitude, positions = stamps[keep], attitude[keep], positions[keep]
    counts, starts = counts[keep], starts[keep]
    R = euler_to_matrix(attitude[:, 0], attitude[:, 1], attitude[:, 2])
    poses = make_poses(R, positions)
    if np.array_equal(starts, np.concatenate([[0], np.cumsum(counts)[:-1]])):
        ordered = world  # already in order: no second copy
    else:
        ordered = np.concatenate([world[s:s + c] for s, c in zip(starts, counts)] or [world[:0]])
    finite = np.isfinite(ordered).all(axis=1)
    if not finite.all():
        dropped["non_finite_soundings"] = int((~finite).sum())
        ping_of = np.repeat(np.arange(len(counts)), counts)[finite]
        ordered = ordered[finite]
        counts = np.bincount(ping_of, minlength=len(counts))
    new_offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    world_to_vehicle_inplace(ordered, poses, new_offsets)
    return Survey(ping_time_s=stamps / 1000.0, soundings=ordered, ping_offsets=new_offsets,
                  provided_poses=poses,
                  meta={"name": path.stem, "source": f"auvlib {path.name}", "dropped": dropped,
                        "vertical_reference": "the .cereal's z (the vehicle's depth: sea surface)"})


def write_auvlib(path: str | Path, t_s: np.ndarray, poses: np.ndarray, world: np.ndarray,
                 offsets: np.ndarray) -> Path:
    """Write pings (times in s, poses (P, 4, 4), world-frame beams) as a .cereal archive."""
    path = Path(path)
    roll, pitch, heading = matrix_to_euler(poses[:, :3, :3])
    stamps = np.round(np.asarray(t_s) * 1000.0).astype(np.int64)
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        fh.write(_COUNT.pack(len(t_s)))
        for k in range(len(t_s)):
            text = np.datetime_as_string(np.datetime64(int(stamps[k]), "ms")).encode()
            beams = np.empty(offsets[k + 1] - offsets[k], dtype=BEAM)
            beams["rows"], beams["cols"] = 3, 1
            beams["xyz"] = world[offsets[k]:offsets[k + 1]]
            fh.write(_HEAD_A.pack(k, len(text)) + text)
            fh.write(_HEAD_B.pack(int(stamps[k]), heading[k], 0.0, pitch[k], roll[k], k == 0,
                                  3, 1, *poses[k, :3, 3], len(beams)))
            fh.write(beams.tobytes())
            fh.write(_COUNT.pack(len(beams)))
            fh.write(np.zeros(len(beams)).tobytes())
    return path


def write_survey_auvlib(survey: Survey, path: str | Path, poses: np.ndarray) -> Path:
    """Write a survey as .cereal, georeferencing its soundings with `poses` (P, 4, 4)."""
    return write_auvlib(path, survey.ping_time_s, poses, survey.world_soundings(poses),
                        survey.ping_offsets)

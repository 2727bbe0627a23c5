"""The in-memory survey: pings with ragged soundings, navigation inputs, poses.

Soundings of all pings live in one flat float64 (N, 3) array in the vehicle frame
(x forward, y left, z up); ping k owns rows `ping_offsets[k]:ping_offsets[k+1]`.
Poses are (P, 4, 4) `T_world_vehicle` arrays in ENU. Optional parts are None.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from bathyslam.compute import thread_map
from bathyslam.errors import SurveyFormatError
from bathyslam.geometry import extent


@dataclass(frozen=True)
class ImuData:
    """IMU samples: specific force (m/s^2, +g up at rest), angular rate (rad/s), field (uT)."""

    t_s: np.ndarray  # (M,)
    accel_mps2: np.ndarray  # (M, 3) body frame
    gyro_rps: np.ndarray  # (M, 3) body frame
    mag_ut: np.ndarray  # (M, 3) body frame


@dataclass(frozen=True)
class DvlData:
    """DVL body-frame velocity; `valid` is False where bottom lock was lost."""

    t_s: np.ndarray  # (K,)
    velocity_mps: np.ndarray  # (K, 3) body frame, NaN where not valid
    valid: np.ndarray  # (K,) bool


@dataclass(frozen=True)
class DepthData:
    """Depth sensor readings as world z (m, negative below the surface)."""

    t_s: np.ndarray  # (J,)
    z_m: np.ndarray  # (J,)


@dataclass(frozen=True)
class AttitudeData:
    """An attitude sensor's own output (an INS or gyrocompass): roll, pitch and heading as
    ZYX Euler angles of R_world_body (rad; yaw ENU, 0 = east). Dead reckoning takes the
    attitude from it instead of filtering the IMU and magnetometer."""

    t_s: np.ndarray  # (A,)
    rpy_rad: np.ndarray  # (A, 3) roll, pitch, yaw


@dataclass(frozen=True)
class FixData:
    """Absolute horizontal position fixes (surface GNSS, USBL) in the survey's local frame,
    each with its stated 1-sigma (m, per horizontal axis)."""

    t_s: np.ndarray  # (F,)
    xy_m: np.ndarray  # (F, 2)
    sigma_m: np.ndarray  # (F,)


WITHHELD_REASONS = ("", "flagged by the vendor", "rejected or extra detection (vendor)",
                    "a depth no seabed has (beyond 12,000 m)")


@dataclass(frozen=True)
class Withheld:
    """Soundings the file flagged: in no stage and no grid, but placed with their ping's pose
    in the LAZ, withheld, with the reason (`WITHHELD_REASONS[reason]`)."""

    ping: np.ndarray  # (M,) int64, the survey ping each belongs to
    soundings: np.ndarray  # (M, 3) float64, vehicle frame
    beam: np.ndarray  # (M,) int32, beam number in its ping as the file numbers them
    reason: np.ndarray  # (M,) uint8, code into WITHHELD_REASONS

    def of_pings(self, pings: np.ndarray, n_pings: int) -> Withheld:
        """Those of the survey pings `pings` (increasing), renumbered as pings 0..len-1."""
        new = np.full(n_pings, -1, dtype=np.int64)
        new[pings] = np.arange(len(pings))
        keep = new[self.ping] >= 0
        return Withheld(new[self.ping[keep]], self.soundings[keep], self.beam[keep],
                        self.reason[keep])


@dataclass(frozen=True)
class Survey:
    """One survey: what every reader returns and every stage consumes."""

    ping_time_s: np.ndarray  # (P,) float64, strictly increasing
    soundings: np.ndarray  # (N, 3) float64, vehicle frame
    ping_offsets: np.ndarray  # (P + 1,) int64, offsets into soundings
    imu: ImuData | None = None
    dvl: DvlData | None = None
    depth: DepthData | None = None
    attitude: AttitudeData | None = None
    fixes: FixData | None = None
    provided_poses: np.ndarray | None = None  # (P, 4, 4) navigation carried by the file
    ping_file: np.ndarray | None = None  # (P,) int, index into meta["files"] (many line files)
    beam: np.ndarray | None = None  # (N,) int32 beam number of each sounding, as the file has it
    withheld: Withheld | None = None  # soundings the file flagged, for the LAZ only
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        validate(self)

    @property
    def n_pings(self) -> int:
        return int(self.ping_time_s.shape[0])

    @property
    def n_soundings(self) -> int:
        return int(self.soundings.shape[0])

    def ping_soundings(self, k: int) -> np.ndarray:
        """Vehicle-frame soundings of ping k, a view (M, 3)."""
        return self.soundings[self.ping_offsets[k] : self.ping_offsets[k + 1]]

    def ping_subset(self, pings: np.ndarray) -> Survey:
        """The pings at the indices `pings` (increasing) with their soundings and poses; the
        sensor streams (IMU, DVL, depth, attitude) and the fixes are left out."""
        counts = self.beams_per_ping()[pings]
        index = sounding_index(self.ping_offsets[pings], counts)

        def pick(a):
            return None if a is None else a[pings]

        return Survey(ping_time_s=self.ping_time_s[pings], soundings=self.soundings[index],
                      ping_offsets=np.r_[0, np.cumsum(counts)].astype(np.int64),
                      provided_poses=pick(self.provided_poses),
                      ping_file=pick(self.ping_file),
                      beam=None if self.beam is None else self.beam[index],
                      withheld=None if self.withheld is None
                      else self.withheld.of_pings(pings, self.n_pings), meta=dict(self.meta))

    def beams_per_ping(self) -> np.ndarray:
        """Number of soundings in each ping, (P,)."""
        return np.diff(self.ping_offsets)

    def ping_index(self) -> np.ndarray:
        """Ping index of every sounding, (N,)."""
        return np.repeat(np.arange(self.n_pings), self.beams_per_ping())

    def world_soundings(self, poses: np.ndarray, chunk_pings: int = 1024, *,
                        threads: int = 1) -> np.ndarray:
        """Soundings georeferenced with per-ping poses (P, 4, 4) -> world (N, 3).

        Works in blocks of pings so memory stays near the size of the output, on `threads`
        threads (numpy's gathers and einsum release the GIL: 0.46 -> 0.25 s for 6 million
        soundings on 2), each block the same whatever the count.
        """
        out = np.empty_like(self.soundings)

        def block(start: int) -> None:
            a, b, world = self._world_block(poses, start, chunk_pings)
            out[a:b] = world

        thread_map(block, range(0, self.n_pings, chunk_pings), threads)
        return out

    def world_extent(self, poses: np.ndarray, chunk_pings: int = 1024, *,
                     threads: int = 1) -> np.ndarray:
        """`geometry.extent` of `world_soundings(poses)`, (2, 3), block by block: the survey
        stage wants only the box, not a second survey-sized array (0.47 GB at 100 %)."""
        if not self.n_soundings:
            raise ValueError("a survey without soundings has no extent")

        def block(start: int) -> np.ndarray | None:
            world = self._world_block(poses, start, chunk_pings)[2]
            return extent(world) if len(world) else None

        boxes = [b for b in thread_map(block, range(0, self.n_pings, chunk_pings), threads)
                 if b is not None]
        return np.stack([np.min([b[0] for b in boxes], axis=0),
                         np.max([b[1] for b in boxes], axis=0)])

    def _world_block(self, poses: np.ndarray, start: int, chunk_pings: int
                     ) -> tuple[int, int, np.ndarray]:
        """Rows a..b of the soundings (pings start..start + chunk_pings) in the world frame."""
        stop = min(start + chunk_pings, self.n_pings)
        a, b = self.ping_offsets[start], self.ping_offsets[stop]
        idx = np.repeat(np.arange(stop - start), np.diff(self.ping_offsets[start:stop + 1]))
        here = poses[start:stop]
        world = np.einsum("nij,nj->ni", here[idx, :3, :3], self.soundings[a:b])
        world += here[idx, :3, 3]
        return a, b, world


def sounding_index(starts: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Indices of the soundings of pings that start at `starts` with `counts` soundings each,
    ping after ping: the gather that reorders or subsets the pings of a flat sounding array."""
    before = np.r_[0, np.cumsum(counts)[:-1]]
    return np.arange(int(np.sum(counts))) + np.repeat(starts - before, counts)


def _fail(name: str, problem: str) -> None:
    raise SurveyFormatError(f"survey {name}: {problem}")


SENSOR_GROUPS = ("imu", "dvl", "depth", "attitude", "fixes")  # time series beside the pings
MAX_COORDINATE_M = 1e8  # no pose of a survey on (or under) the Earth lies farther out


def validate(s: Survey) -> None:
    """Check dtypes, shapes, offsets, finiteness, rotations and sensor lengths; raise
    SurveyFormatError on the first problem."""
    name = s.meta.get("name", "<survey>")
    p = s.ping_time_s.shape[0] if s.ping_time_s.ndim == 1 else -1
    if p < 0:
        _fail(name, "ping_time_s must be 1-D")
    for label, array, kinds in (("ping_time_s", s.ping_time_s, "f"),
                                ("soundings", s.soundings, "f"),
                                ("ping_offsets", s.ping_offsets, "iu")):
        if array.dtype.kind not in kinds:
            _fail(name, f"{label} must be {'real numbers' if kinds == 'f' else 'integers'}, "
                        f"got {array.dtype}")
    if s.soundings.ndim != 2 or s.soundings.shape[1] != 3:
        _fail(name, f"soundings must be (N, 3), got {s.soundings.shape}")
    off = s.ping_offsets
    if off.shape != (p + 1,):
        _fail(name, f"ping_offsets must have {p + 1} entries, got {off.shape}")
    if off[0] != 0 or off[-1] != s.soundings.shape[0] or np.any(np.diff(off) < 0):
        _fail(name, "ping_offsets must rise from 0 to the number of soundings")
    if not np.all(np.isfinite(s.ping_time_s)) or np.any(np.diff(s.ping_time_s) <= 0):
        _fail(name, "ping times must be finite and strictly increasing")
    for a in range(0, s.soundings.shape[0], 1 << 22):  # in blocks: no N x 3 temporary
        if not np.isfinite(s.soundings[a:a + (1 << 22)]).all():
            _fail(name, "soundings contain NaN or inf")
    if s.provided_poses is not None:
        check_poses(s.provided_poses, p, f"survey {name}: provided_poses")
    if s.ping_file is not None and s.ping_file.shape != (p,):
        _fail(name, f"ping_file must be ({p},), got {s.ping_file.shape}")
    if s.beam is not None and s.beam.shape != (s.soundings.shape[0],):
        _fail(name, f"beam must be ({s.soundings.shape[0]},), got {s.beam.shape}")
    w = s.withheld
    if w is not None:
        m = len(w.ping)
        if w.soundings.shape != (m, 3) or w.beam.shape != (m,) or w.reason.shape != (m,):
            _fail(name, f"withheld: ping, soundings, beam and reason must be {m} long")
        if m and (w.ping.min() < 0 or w.ping.max() >= p or not np.isfinite(w.soundings).all()):
            _fail(name, "withheld: a ping index outside the survey or a non-finite sounding")
    for group in SENSOR_GROUPS:
        data = getattr(s, group)
        if data is None:
            continue
        n = len(data.t_s)
        for key, value in vars(data).items():
            value = np.asarray(value)
            width = 2 if key == "xy_m" else 3
            if value.shape[:1] != (n,) or (value.ndim == 2 and value.shape[1] != width):
                _fail(name, f"{group}.{key} has shape {value.shape}; {group}.t_s has {n} samples")
            if key != "valid" and value.dtype.kind != "f":
                _fail(name, f"{group}.{key} must be real numbers, got {value.dtype}")
        t = np.asarray(data.t_s)
        if not np.all(np.isfinite(t)):
            _fail(name, f"{group}.t_s contains NaN or inf")
        if group in ("attitude",
                     "fixes") and not all(np.isfinite(v).all() for v in vars(data).values()):
            _fail(name, f"{group} contains NaN or inf")
        if group == "fixes" and np.any(data.sigma_m <= 0):
            _fail(name, f"fixes: sigma_m must be > 0 (fix {int(np.argmax(data.sigma_m <= 0))})")
        back = np.flatnonzero(np.diff(t) < 0)
        if len(back):  # DR would interpolate the stream as if it were in order
            _fail(name, f"{group}.t_s goes back in time at sample {back[0] + 1} ({t[back[0]]:.3f} "
                        f"-> {t[back[0] + 1]:.3f} s; {len(back)} such steps): the {group} "
                        f"samples must be in time order")


def check_poses(poses: np.ndarray, p: int, label: str) -> None:
    """Raise SurveyFormatError (`label`: what and where) unless `poses` are (p, 4, 4) finite
    rigid transforms on the Earth."""
    def fail(problem: str) -> None:
        raise SurveyFormatError(f"{label}: {problem}")

    if poses.dtype.kind != "f" or poses.shape != (p, 4, 4):
        fail(f"must be ({p}, 4, 4) real numbers, got {poses.shape} {poses.dtype}")
    if not np.all(np.isfinite(poses)):
        fail("contain NaN or inf")
    far = np.abs(poses[:, :3, 3]).max(axis=1) > MAX_COORDINATE_M
    if far.any():
        k = int(np.argmax(far))
        fail(f"ping {k} lies {np.abs(poses[k, :3, 3]).max():.3g} m out, beyond any place on Earth")
    R = poses[:, :3, :3]
    bad = np.abs(np.einsum("pji,pjk->pik", R, R) - np.eye(3)).max(axis=(1, 2)) > 1e-4
    bad |= np.linalg.det(R) < 0
    if bad.any():
        fail(f"ping {int(np.argmax(bad))} has no rotation (not orthonormal with determinant 1)")

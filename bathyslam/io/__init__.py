"""Survey readers and writers, one module per format, behind one registry.

`open_path(path)` reads a survey file or folder, guessing the format from the path unless
told, and merges a folder, glob or list of line files into one survey (`dataset.open_survey`
opens the survey a config describes). Every survey comes out in its local frame
(`localise`, or the vendor readers' own projection) with soundings beyond `MAX_RANGE_M`
dropped and counted. Reader modules are imported lazily.
"""

from __future__ import annotations

import glob
import importlib
import stat
from dataclasses import replace
from pathlib import Path

import numpy as np

from bathyslam.errors import BathyslamError
from bathyslam.survey import Survey, Withheld, sounding_index


READERS: dict[str, str] = {  # format -> "module:function" under bathyslam.io, imported lazily
    "bathyslam": "native:read_survey", "auvlib": "auvlib:read_auvlib",
    "seaward": "seaward:read_seaward", "table": "table:read_table", "gsf": "gsf:read_gsf",
    "kongsberg_all": "kongsberg_all:read_kongsberg_all", "kmall": "kmall:read_kmall",
    "xtf": "xtf:read_xtf"}
GEOGRAPHIC = {"gsf", "kongsberg_all", "kmall", "xtf"}  # readers that project fixes into a CRS
SUFFIXES = {".npz": "bathyslam", ".cereal": "auvlib", ".csv": "table", ".parquet": "table",
            ".gsf": "gsf", ".all": "kongsberg_all", ".mb56": "kongsberg_all",
            ".mb57": "kongsberg_all", ".mb58": "kongsberg_all", ".kmall": "kmall", ".xtf": "xtf"}
LOCAL_LIMIT_M = 1e4  # provided positions beyond this are projected coordinates: move the origin
MAX_RANGE_M = 15_000.0  # no sounding lies farther from its sonar (the deepest sea is 11 km)
MAX_MERGE_M = 500_000.0  # line files of one survey start within this of the first one


def detect_format(path: Path) -> str:
    """Format of a survey path, from its suffix or folder contents."""
    path = Path(path)
    if path.suffix.lower() in SUFFIXES:
        return SUFFIXES[path.suffix.lower()]
    if path.is_dir() and (path / "survey.npz").exists():
        return "bathyslam"
    if path.is_dir() and (path / "odom.csv").exists():
        return "seaward"
    if path.is_dir() and any(path.glob("navigation.*")):
        return "table"
    if not path.exists():
        raise BathyslamError(f"{path}: no such file or folder")
    raise BathyslamError(f"{path}: cannot tell the survey format; set dataset.format")


GENERIC_STEMS = {"survey", "data", "soundings", "navigation", "odom"}


def survey_name(path: str | Path) -> str:
    """A survey's name from its path: the file's stem, or the folder's name for a file with a
    generic one (`north_river/survey.npz` is "north_river", not "survey")."""
    path = Path(path).resolve()
    generic = path.stem.lower() in GENERIC_STEMS and path.parent.name
    return path.parent.name if generic else path.stem


def read_path(path: Path, fmt: str, *, crs: str = "auto", frame: str = "vehicle") -> Survey:
    """Read a survey file of a known format into the local frame, CRS and origin in its meta
    (`crs` for readers of geographic fixes and to label projected ones; `frame` for tables)."""
    refuse_special_files(Path(path))
    module, function = READERS[fmt].split(":")
    reader = getattr(importlib.import_module(f"bathyslam.io.{module}"), function)
    options = {"crs": crs} if fmt in GEOGRAPHIC else {"frame": frame} if fmt == "table" else {}
    survey = drop_far_soundings(reader(Path(path), **options))
    if str(survey.meta.get("name", "")).lower() in GENERIC_STEMS | {""}:
        survey = replace(survey, meta={**survey.meta, "name": survey_name(path)})
    return survey if fmt in GEOGRAPHIC else localise(survey, crs)


def refuse_special_files(path: Path) -> None:
    """One line for a survey path that is, or a survey folder that holds, a FIFO, socket or
    device: reading one would block forever or never end."""
    def special(p: Path) -> bool:
        mode = p.stat().st_mode if p.exists() else 0
        return bool(mode) and not (stat.S_ISREG(mode) or stat.S_ISDIR(mode))

    found = [path] if special(path) else []
    if path.is_dir() and not found:
        found = [p for p in path.rglob("*") if special(p)][:1]
    if found:
        raise BathyslamError(f"{found[0]}: not a regular file (a FIFO, socket or device); "
                             "survey files must be plain files")


def drop_far_soundings(survey: Survey) -> Survey:
    """The survey without soundings beyond `MAX_RANGE_M` of their sonar, counted in
    meta["dropped"]: one far outlier would otherwise size every grid (and the memory)."""
    far = np.zeros(survey.n_soundings, dtype=bool)
    for a in range(0, survey.n_soundings, 1 << 22):
        block = survey.soundings[a:a + (1 << 22)]
        far[a:a + len(block)] = np.einsum("ij,ij->i", block, block) > MAX_RANGE_M**2
    if not far.any():
        return survey
    counts = np.bincount(survey.ping_index()[~far], minlength=survey.n_pings)
    dropped = {**survey.meta.get("dropped", {}), "beyond_15_km": int(far.sum())}
    return replace(survey, soundings=survey.soundings[~far],
                   ping_offsets=np.r_[0, np.cumsum(counts)].astype(np.int64),
                   beam=None if survey.beam is None else survey.beam[~far],
                   meta={**survey.meta, "dropped": dropped})


def localise(survey: Survey, crs: str = "auto") -> Survey:
    """A survey in projected coordinates (.cereal, tables) moved to the local frame: the
    origin is its first provided position, rounded to the metre, when that lies beyond
    `LOCAL_LIMIT_M` (a local or simulated frame keeps origin 0); `crs` labels it."""
    from bathyslam.crs import Georef, parse_crs

    origin, poses = (0.0, 0.0), survey.provided_poses
    if poses is not None and len(poses) and np.abs(poses[0, :2, 3]).max() > LOCAL_LIMIT_M:
        origin = (float(np.round(poses[0, 0, 3])), float(np.round(poses[0, 1, 3])))
        poses = poses.copy()
        poses[:, :2, 3] -= origin
    meta = {**survey.meta, "crs": None, "origin_m": list(origin)}
    if crs != "auto":
        first = (0.0, 0.0) if poses is None or not len(poses) else tuple(poses[0, :2, 3])
        meta.update(Georef(parse_crs(crs), origin).meta(first))
    return replace(survey, provided_poses=poses, meta=meta)


def open_path(path: str | Path | list, fmt: str = "auto", *, crs: str = "auto",
              frame: str = "vehicle") -> Survey:
    """Open a survey file or folder, a glob or a list of line files (merged into one survey,
    all in the first file's CRS), choosing each reader from its path unless `fmt` is given."""
    from bathyslam.crs import check_covers

    files = survey_paths(path)
    surveys: list[Survey] = []
    for f in files:
        label = surveys[0].meta.get("crs") if surveys else None
        surveys.append(read_path(f, detect_format(f) if fmt == "auto" else fmt,
                                 crs=label or crs, frame=frame))
        where = surveys[0].meta.get("origin_wgs84")
        if len(surveys) == 1 and crs != "auto" and where:  # the user's CRS: is it for here?
            check_covers(surveys[0].meta["crs"], where["lat_deg"], where["lon_deg"])
    return surveys[0] if len(surveys) == 1 else merge_lines(surveys, files)


def survey_paths(path: Path | list[Path]) -> list[Path]:
    """The files a `dataset.path` names: a list, a glob (unless a file has that very name), a
    folder of vendor line files, or one file or survey folder."""
    if isinstance(path, list):
        return [Path(p) for p in path]
    text = str(path)
    if any(c in text for c in "*?[") and not Path(text).exists():  # a real name is taken as is
        found = sorted(Path(p) for p in glob.glob(text))
        if not found:
            raise BathyslamError(f"{text}: the glob matches no file")
        return found
    path = Path(path)
    if path.is_dir() and not any((path / f).exists() for f in ("survey.npz", "odom.csv")) \
            and not any(path.glob("navigation.*")):
        lines = sorted(p for p in path.iterdir() if SUFFIXES.get(p.suffix.lower()) in GEOGRAPHIC)
        if lines:
            return lines
    return [path]


def merge_lines(surveys: list[Survey], files: list[Path]) -> Survey:
    """Line files of one survey into one, pings in time order, all in the first file's CRS
    and local frame; `ping_file` keeps each ping's file (its survey line)."""
    crs = {s.meta.get("crs") for s in surveys}
    if len(crs) > 1:
        raise BathyslamError(f"{files[0].parent}: the files are in different CRSs "
                             f"{sorted(map(str, crs))}")
    if any(s.provided_poses is None for s in surveys):
        raise BathyslamError(f"{files[0].parent}: only files with their own navigation can be "
                             f"merged")
    origin = np.array(surveys[0].meta.get("origin_m", (0.0, 0.0)))
    poses = []
    for s, f in zip(surveys, files):
        p = s.provided_poses.copy()
        p[:, :2, 3] += np.array(s.meta.get("origin_m", (0.0, 0.0))) - origin
        away = float(np.hypot(*p[0, :2, 3])) if len(p) else 0.0
        if away > MAX_MERGE_M:
            raise BathyslamError(f"{f}: starts {away / 1000:,.0f} km from {files[0].name}: not "
                                 "one survey (give each region's files as a survey of its own)")
        poses.append(p)
    t = np.concatenate([s.ping_time_s for s in surveys])
    order = np.argsort(t, kind="stable")
    if np.any(np.diff(t[order]) <= 0):
        k = int(np.argmax(np.diff(t[order]) <= 0))
        raise BathyslamError(f"{files[0].parent}: two files have a ping at t = {t[order][k]:.3f} s "
                             "(the same line twice?)")
    ping_file = np.concatenate([np.full(s.n_pings, i) for i, s in enumerate(surveys)])[order]
    counts = np.concatenate([s.beams_per_ping() for s in surveys])[order]
    first = np.cumsum([0] + [s.n_soundings for s in surveys[:-1]])  # of each file, in the concat
    starts = np.concatenate([s.ping_offsets[:-1] + f for s, f in zip(surveys, first)])[order]
    soundings = np.concatenate([s.soundings for s in surveys])
    index = sounding_index(starts, counts)
    dropped: dict[str, int] = {}
    for s in surveys:
        for key, value in s.meta.get("dropped", {}).items():
            dropped[key] = dropped.get(key, 0) + value
    meta = {**surveys[0].meta, "name": files[0].parent.name or surveys[0].meta.get("name"),
            "source": f"{len(files)} files in {files[0].parent}", "dropped": dropped,
            "files": [str(f) for f in files]}
    beam = None if any(s.beam is None for s in surveys) else \
        np.concatenate([s.beam for s in surveys])[index]
    return Survey(ping_time_s=t[order], soundings=soundings[index],
                  ping_offsets=np.r_[0, np.cumsum(counts)].astype(np.int64),
                  provided_poses=np.concatenate(poses)[order], ping_file=ping_file, beam=beam,
                  withheld=_merged_withheld(surveys, order), meta=meta)


def _merged_withheld(surveys: list[Survey], order: np.ndarray) -> Withheld | None:
    """The line files' withheld soundings, their pings renumbered into the merged order."""
    if all(s.withheld is None for s in surveys):
        return None
    merged_of = np.empty(len(order), dtype=np.int64)
    merged_of[order] = np.arange(len(order))  # concatenated ping -> merged ping
    first = np.cumsum([0] + [s.n_pings for s in surveys[:-1]])
    parts = [(s.withheld, f) for s, f in zip(surveys, first) if s.withheld is not None]
    return Withheld(ping=np.concatenate([merged_of[w.ping + f] for w, f in parts]),
                    soundings=np.concatenate([w.soundings for w, _ in parts]),
                    beam=np.concatenate([w.beam for w, _ in parts]),
                    reason=np.concatenate([w.reason for w, _ in parts]))

"""Survey readers and writers, one module per format, behind one registry.

`open_survey(config)` returns a `Survey` for any configured dataset; `open_path(path)` guesses
the format from the path alone (used by `info`). Reader modules are imported lazily.
"""

from __future__ import annotations

import importlib
from dataclasses import replace
from pathlib import Path
import numpy as np

from bathyslam.config import BathySlamConfig
from bathyslam.errors import BathyslamError
from bathyslam.survey import Survey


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
    return path.parent.name if path.stem.lower() in GENERIC_STEMS and path.parent.name else path.stem


def read_path(path: Path, fmt: str, *, crs: str = "auto", frame: str = "vehicle") -> Survey:
    """Read a survey file of a known format into the local frame, CRS and origin in its meta
    (`crs` for readers of geographic fixes and to label projected ones; `frame` for tables)."""
    module, function = READERS[fmt].split(":")
    reader = getattr(importlib.import_module(f"bathyslam.io.{module}"), function)
    options = {"crs": crs} if fmt in GEOGRAPHIC else {"frame": frame} if fmt == "table" else {}
    survey = reader(Path(path), **options)
    if str(survey.meta.get("name", "")).lower() in GENERIC_STEMS | {""}:
        survey = replace(survey, meta={**survey.meta, "name": survey_name(path)})
    return survey if fmt in GEOGRAPHIC else localise(survey, crs)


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


def attach_truth(survey: Survey, truth_path: Path) -> Survey:
    """Add the true poses of a bathyslam-format truth survey, matched by ping time."""
    from bathyslam.io.native import read_survey

    truth = read_survey(truth_path)
    if truth.true_poses is None:
        raise BathyslamError(f"{truth_path}: has no true poses")
    true_poses = truth.true_poses.copy()
    true_poses[:, :2, 3] -= survey.meta.get("origin_m", (0.0, 0.0))  # into the survey's frame
    k = np.clip(np.searchsorted(truth.ping_time_s, survey.ping_time_s), 0, truth.n_pings - 1)
    matched = np.abs(truth.ping_time_s[k] - survey.ping_time_s) < 5e-4
    if not matched.all():
        raise BathyslamError(f"{truth_path}: no true pose for ping time "
                             f"{survey.ping_time_s[np.argmax(~matched)]:.3f} s")
    return replace(survey, true_poses=true_poses[k])


def open_path(path: str | Path) -> Survey:
    """Open a survey file or folder, choosing the reader from the path."""
    return read_path(Path(path), detect_format(Path(path)))


def open_survey(config: BathySlamConfig) -> Survey:
    """The survey a config describes: simulated, or read with the configured reader."""
    ds = config.dataset
    if ds.format == "synthetic":
        from bathyslam.sim.simulate import simulate

        return localise(simulate(config.simulation, config.seed, name=config.name).survey)
    if ds.path is None:
        src = config._source or "the config"
        raise BathyslamError(f"{src}: dataset.path is not set (edit it or pass --set dataset.path=...)")
    fmt = detect_format(ds.path) if ds.format == "auto" else ds.format
    survey = read_path(ds.path, fmt, crs=ds.crs, frame=ds.frame)
    return attach_truth(survey, ds.truth) if ds.truth is not None else survey

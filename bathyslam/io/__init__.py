"""Survey readers and writers, one module per format, behind one registry.

`open_survey(config)` returns a `Survey` for any configured dataset; `open_path(path)` guesses
the format from the path alone (used by `info`). Reader modules are imported lazily.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Callable

import numpy as np

from bathyslam.config import BathySlamConfig
from bathyslam.errors import BathyslamError
from bathyslam.survey import Survey


def _read_native(path: Path) -> Survey:
    from bathyslam.io.native import read_survey

    return read_survey(path)


def _read_auvlib(path: Path) -> Survey:
    from bathyslam.io.auvlib import read_auvlib

    return read_auvlib(path)


def _read_seaward(path: Path) -> Survey:
    from bathyslam.io.seaward import read_seaward

    return read_seaward(path)


def _read_table(path: Path, frame: str = "vehicle") -> Survey:
    from bathyslam.io.table import read_table

    return read_table(path, frame)


READERS: dict[str, Callable[..., Survey]] = {"bathyslam": _read_native, "auvlib": _read_auvlib,
                                             "seaward": _read_seaward, "table": _read_table}


def detect_format(path: Path) -> str:
    """Format of a survey path, from its suffix or folder contents."""
    path = Path(path)
    if path.suffix == ".npz" or (path.is_dir() and (path / "survey.npz").exists()):
        return "bathyslam"
    if path.suffix == ".cereal":
        return "auvlib"
    if path.is_dir() and (path / "odom.csv").exists():
        return "seaward"
    if path.suffix in (".csv", ".parquet") or (path.is_dir() and any(path.glob("navigation.*"))):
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


def read_path(path: Path, fmt: str, **options) -> Survey:
    """Read a survey file of a known format (options go to readers that take them)."""
    survey = READERS[fmt](Path(path), **options)
    if str(survey.meta.get("name", "")).lower() in GENERIC_STEMS | {""}:
        survey = replace(survey, meta={**survey.meta, "name": survey_name(path)})
    return survey


def attach_truth(survey: Survey, truth_path: Path) -> Survey:
    """Add the true poses of a bathyslam-format truth survey, matched by ping time."""
    from bathyslam.io.native import read_survey

    truth = read_survey(truth_path)
    if truth.true_poses is None:
        raise BathyslamError(f"{truth_path}: has no true poses")
    k = np.clip(np.searchsorted(truth.ping_time_s, survey.ping_time_s), 0, truth.n_pings - 1)
    matched = np.abs(truth.ping_time_s[k] - survey.ping_time_s) < 5e-4
    if not matched.all():
        raise BathyslamError(f"{truth_path}: no true pose for ping time "
                             f"{survey.ping_time_s[np.argmax(~matched)]:.3f} s")
    return replace(survey, true_poses=truth.true_poses[k])


def open_path(path: str | Path) -> Survey:
    """Open a survey file or folder, choosing the reader from the path."""
    return read_path(Path(path), detect_format(Path(path)))


def open_survey(config: BathySlamConfig) -> Survey:
    """The survey a config describes: simulated, or read with the configured reader."""
    ds = config.dataset
    if ds.format == "synthetic":
        from bathyslam.sim.simulate import simulate

        return simulate(config.simulation, config.seed, name=config.name).survey
    if ds.path is None:
        src = config._source or "the config"
        raise BathyslamError(f"{src}: dataset.path is not set (edit it or pass --set dataset.path=...)")
    options = {"frame": ds.frame} if ds.format == "table" else {}
    survey = read_path(ds.path, ds.format, **options)
    return attach_truth(survey, ds.truth) if ds.truth is not None else survey

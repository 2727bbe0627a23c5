"""Survey readers and writers, one module per format, behind one registry.

`open_survey(config)` returns a `Survey` for any configured dataset; `open_path(path)` guesses
the format from the path alone (used by `info`). Reader modules are imported lazily.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable

from bathyslam.config import BathySlamConfig
from bathyslam.errors import BathyslamError
from bathyslam.survey import Survey


def _read_native(path: Path) -> Survey:
    from bathyslam.io.native import read_survey

    return read_survey(path)


READERS: dict[str, Callable[[Path], Survey]] = {"bathyslam": _read_native}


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


def read_path(path: Path, fmt: str) -> Survey:
    """Read a survey file of a known format."""
    reader = READERS.get(fmt)
    if reader is None:
        raise BathyslamError(f"{path}: no reader for format '{fmt}' is available in this version")
    return reader(Path(path))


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
    return read_path(ds.path, ds.format)

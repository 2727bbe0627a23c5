"""bathyslam's own survey file: one `.npz` archive, readable with numpy alone.

Each array is a `.npy` member; `meta` is a JSON string holding the format name and version,
the survey's name and origin and, for simulated surveys, the generating config. Members
carry a fixed time stamp so the same survey always gives the same bytes. Files are written
to a temporary name and renamed, so a failed write never leaves half a file.
"""

from __future__ import annotations

import json
import os
import zipfile
from pathlib import Path
from typing import Any, Callable

import numpy as np

from bathyslam.errors import SurveyFormatError
from bathyslam.io import survey_name
from bathyslam.survey import (AttitudeData, DepthData, DvlData, FixData, ImuData, Survey,
                              Withheld)
from bathyslam.truth import Truth

FORMAT_NAME = "bathyslam-survey"
FORMAT_VERSION = 1
SURVEY_FILE = "survey.npz"
_GROUPS = {"imu": ImuData, "dvl": DvlData, "depth": DepthData, "attitude": AttitudeData,
           "fixes": FixData, "withheld": Withheld}


def survey_arrays(survey: Survey, truth: Truth | None = None) -> dict[str, np.ndarray]:
    """Flatten a survey (and its truth, as `true_poses`) into named arrays (groups as
    `imu.t_s`, ...)."""
    arrays = {"ping_time_s": survey.ping_time_s, "soundings": survey.soundings,
              "ping_offsets": survey.ping_offsets}
    if truth is not None:
        arrays["true_poses"] = truth.poses
    for label in ("provided_poses", "ping_file", "beam"):
        if getattr(survey, label) is not None:
            arrays[label] = getattr(survey, label)
    for group in _GROUPS:
        data = getattr(survey, group)
        if data is not None:
            for key, value in vars(data).items():
                arrays[f"{group}.{key}"] = value
    return arrays


def write_npz_atomic(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """Write arrays as an uncompressed .npz with fixed member time stamps, atomically."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_STORED, allowZip64=True) as zf:
            for key, value in arrays.items():
                info = zipfile.ZipInfo(f"{key}.npy", date_time=(1980, 1, 1, 0, 0, 0))
                with zf.open(info, "w", force_zip64=True) as fh:
                    np.lib.format.write_array(fh, np.asanyarray(value), allow_pickle=False)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_survey(survey: Survey, path: str | Path, truth: Truth | None = None) -> Path:
    """Write `survey` (and `truth`, if given) to `path` (a folder gets `survey.npz` inside
    it); returns the file."""
    path = Path(path)
    if path.suffix != ".npz":
        path.mkdir(parents=True, exist_ok=True)
        path = path / SURVEY_FILE
    meta = dict(survey.meta, format=FORMAT_NAME, version=FORMAT_VERSION)
    arrays = survey_arrays(survey, truth)
    arrays["meta"] = np.array(json.dumps(meta, sort_keys=True))
    write_npz_atomic(path, arrays)
    return path


def resolve(path: str | Path) -> Path:
    """The survey file for a path that is either the .npz itself or its folder."""
    path = Path(path)
    return path / SURVEY_FILE if path.is_dir() else path


def read_survey(path: str | Path) -> Survey:
    """Read a survey written by `write_survey`, without its truth (`read_truth`); raises
    SurveyFormatError naming the file."""
    path, arrays, meta = _members(path, lambda key: key != "true_poses")
    try:
        groups = {}
        for group, cls in _GROUPS.items():
            keys = [k for k in arrays if k.startswith(group + ".")]
            if keys:
                groups[group] = cls(**{k.split(".", 1)[1]: arrays.pop(k) for k in keys})
        meta = {k: v for k, v in meta.items() if k not in ("format", "version")}
        meta.setdefault("name", survey_name(path))
        return Survey(**arrays, **groups, meta=meta)
    except (TypeError, ValueError, IndexError) as err:
        raise SurveyFormatError(f"{path}: unexpected or missing members ({err})"[:300]) from None


def read_truth(path: str | Path) -> tuple[np.ndarray, Truth] | None:
    """The ping times and the ground truth a survey file written by `write_survey` carries
    (None: it carries none), read from those two members alone, not the soundings."""
    path, arrays, _ = _members(path, lambda key: key in ("ping_time_s", "true_poses"))
    if "true_poses" not in arrays:
        return None
    if "ping_time_s" not in arrays:
        raise SurveyFormatError(f"{path}: unexpected or missing members (no ping_time_s)")
    try:
        truth = Truth(poses=arrays["true_poses"])
    except SurveyFormatError as err:
        raise SurveyFormatError(f"{path}: {err}") from None
    times = arrays["ping_time_s"]
    if times.ndim != 1 or len(truth.poses) != len(times):
        raise SurveyFormatError(f"{path}: true_poses has {len(truth.poses)} poses for "
                                f"{len(times)} pings")
    if times.dtype.kind != "f" or not np.all(np.isfinite(times)) or np.any(np.diff(times) <= 0):
        raise SurveyFormatError(f"{path}: ping times must be finite and strictly increasing")
    return times, truth


def _members(path: str | Path, wanted: Callable[[str], bool]
             ) -> tuple[Path, dict[str, np.ndarray], dict[str, Any]]:
    """The file, the `wanted` members of a survey file (each read only if wanted) and its
    checked meta; raises SurveyFormatError naming the file."""
    path = resolve(path)
    if not path.exists():
        raise SurveyFormatError(f"{path}: file not found")
    try:
        with np.load(path, allow_pickle=False) as npz:
            arrays = {key: npz[key] for key in npz.files if key == "meta" or wanted(key)}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as err:
        raise SurveyFormatError(f"{path}: not a readable bathyslam survey ({err})"[:300]) from None
    except MemoryError:
        raise SurveyFormatError(f"{path}: a member's header claims more data than memory holds "
                                "(corrupt)") from None
    try:
        meta = json.loads(str(arrays.pop("meta")))
    except (KeyError, json.JSONDecodeError):
        raise SurveyFormatError(f"{path}: missing or corrupt 'meta' member") from None
    if not isinstance(meta, dict):
        raise SurveyFormatError(f"{path}: 'meta' member is not a JSON object")
    if meta.get("format") != FORMAT_NAME:
        raise SurveyFormatError(f"{path}: not a bathyslam survey file")
    if meta.get("version") != FORMAT_VERSION:
        raise SurveyFormatError(f"{path}: unsupported format version {meta.get('version')}")
    return path, arrays, meta

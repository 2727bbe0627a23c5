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
    """Read a survey written by `write_survey`, without its truth; raises SurveyFormatError
    naming the file."""
    return read_with_truth(path)[0]


def read_with_truth(path: str | Path) -> tuple[Survey, Truth | None]:
    """A survey written by `write_survey` and the ground truth it carries (or None)."""
    path = resolve(path)
    if not path.exists():
        raise SurveyFormatError(f"{path}: file not found")
    try:
        with np.load(path, allow_pickle=False) as npz:
            arrays = {key: npz[key] for key in npz.files}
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
    try:
        groups = {}
        for group, cls in _GROUPS.items():
            keys = [k for k in arrays if k.startswith(group + ".")]
            if keys:
                groups[group] = cls(**{k.split(".", 1)[1]: arrays.pop(k) for k in keys})
        meta = {k: v for k, v in meta.items() if k not in ("format", "version")}
        meta.setdefault("name", survey_name(path))
        true_poses = arrays.pop("true_poses", None)
        survey = Survey(**arrays, **groups, meta=meta)
    except (TypeError, ValueError, IndexError) as err:
        raise SurveyFormatError(f"{path}: unexpected or missing members ({err})"[:300]) from None
    try:
        truth = None if true_poses is None else Truth(poses=true_poses)
    except SurveyFormatError as err:
        raise SurveyFormatError(f"{path}: {err}") from None
    if truth is not None and len(truth.poses) != survey.n_pings:
        raise SurveyFormatError(f"{path}: true_poses has {len(truth.poses)} poses for "
                                f"{survey.n_pings} pings")
    return survey, truth

"""Write a simulated survey the way real data arrives, so the real readers are exercised.

As `.cereal` (auvlib): pos_/attitude are the dead-reckoned navigation (the caller's, from
the simulated sensors), beams are georeferenced with it, times are POSIX milliseconds from
`EPOCH_S`; the ground truth goes beside it in bathyslam's own format with the same times,
and the fixes (if any) in fixes.csv, as `dataset.fixes` reads them.
As GSF line files: the same navigation placed on the Earth at `ANCHOR` (the simulator's
origin), soundings levelled per ping; the truth beside them in projected coordinates.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from bathyslam.io.auvlib import write_survey_auvlib
from bathyslam.io.fixes import write_fixes
from bathyslam.io.native import write_survey
from bathyslam.survey import Survey
from bathyslam.truth import Truth

EPOCH_S = 1_546_300_800.0  # 2019-01-01T00:00:00Z, so time stamps look like a real survey's
ANCHOR = (51.37, 3.14)  # lat, lon of the simulator's origin in GSF exports (off Belgium)


def export_auvlib(survey: Survey, truth: Truth, navigation: np.ndarray, folder: str | Path,
                  name: str) -> tuple[Path, Path]:
    """Write `<folder>/<name>.cereal` with the pings' `navigation` (P, 4, 4), the truth
    `<folder>/truth/survey.npz` and, when the survey has fixes, `<folder>/fixes.csv` (the
    file's frame and clock: `dataset.fixes`)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    shifted = replace(survey, ping_time_s=survey.ping_time_s + EPOCH_S)
    cereal = write_survey_auvlib(shifted, folder / f"{name}.cereal", navigation)
    if survey.fixes is not None:
        write_fixes(folder / "fixes.csv", replace(survey.fixes, t_s=survey.fixes.t_s + EPOCH_S))
    return cereal, write_survey(_truth_only(shifted), folder / "truth", truth)


def _truth_only(survey: Survey) -> Survey:
    """The survey without its sensor streams and fixes: what a truth file holds."""
    return replace(survey, imu=None, dvl=None, depth=None, attitude=None, fixes=None)


def export_gsf(survey: Survey, truth: Truth, navigation: np.ndarray, folder: str | Path,
               name: str, lines: int = 2) -> tuple[list[Path], Path]:
    """Write `<folder>/<name>_line<k>.gsf` (the pings split into `lines` files, placed with
    their `navigation`) and the truth `<folder>/truth/survey.npz` (projected coordinates of
    the files' CRS)."""
    from bathyslam.crs import Georef
    from bathyslam.io.gsf import write_gsf

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    georef = Georef.for_fixes(np.array([ANCHOR[0]]), np.array([ANCHOR[1]]))
    shifted = replace(survey, ping_time_s=survey.ping_time_s + EPOCH_S)
    files = []
    for k, pings in enumerate(np.array_split(np.arange(survey.n_pings), lines)):
        part = shifted.ping_subset(pings)
        files.append(write_gsf(folder / f"{name}_line{k + 1}.gsf", part, navigation[pings],
                               georef))
    projected = truth.shifted(-np.asarray(georef.origin_m, dtype=float))
    return files, write_survey(_truth_only(shifted), folder / "truth", projected)

"""Write a simulated survey the way real data arrives, so the real readers are exercised.

As `.cereal` (auvlib): pos_/attitude are the dead-reckoned navigation computed from the
simulated sensors, beams are georeferenced with it, times are POSIX milliseconds from
`EPOCH_S`; the ground truth goes beside it in bathyslam's own format with the same times.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

from bathyslam.config import NavigationConfig
from bathyslam.io.auvlib import write_survey_auvlib
from bathyslam.io.native import write_survey
from bathyslam.navigation import dead_reckon
from bathyslam.survey import Survey

EPOCH_S = 1_546_300_800.0  # 2019-01-01T00:00:00Z, so time stamps look like a real survey's


def export_auvlib(survey: Survey, nav: NavigationConfig, folder: str | Path,
                  name: str) -> tuple[Path, Path]:
    """Write `<folder>/<name>.cereal` and the truth `<folder>/truth/survey.npz`."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    dr = dead_reckon(survey, nav)
    shifted = replace(survey, ping_time_s=survey.ping_time_s + EPOCH_S)
    cereal = write_survey_auvlib(shifted, folder / f"{name}.cereal", dr.poses)
    truth = write_survey(replace(shifted, imu=None, dvl=None, depth=None), folder / "truth")
    return cereal, truth

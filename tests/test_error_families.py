"""One small survey per navigation error family (`simulation.sensors.family`): the default
back end must take most of the DR's error out on each, and the deviation-only heading model (a
compass's) must do worse on a gyro's wandering bias. The survey is 2 km of track whose DR
drifts 3-13 m; what loops leave on it is about a metre, so the bound is looser than
bench_error_models' 0.35 on the demo survey (benchmarks/results/error_models.md)."""

from __future__ import annotations

import pytest

from bathyslam.compute import executor
from bathyslam.config import config_from_dict
from bathyslam.pipeline import Run
from test_pipeline import SMALL

# the strong misalignment (2 deg) shears SMALL's +-200 m submaps by +-7 m across track: none
# of their loops registers, so the mild one (0.5 deg) is the test's
LEVELS = {"compass": "strong", "gyro": "strong", "dvl_scale": "strong", "dvl_drift": "strong",
          "misalignment": "mild"}
RATIO = 0.6


def _ate(tmp_path, family: str, level: str = "strong", **graph) -> tuple[float, float]:
    """(DR, optimised) ATE of SMALL's survey with the family's errors, through the core."""
    sensors = {"quality": "poor", "family": family, "level": level}
    cfg = config_from_dict({**SMALL, "simulation": {**SMALL["simulation"], "sensors": sensors},
                            "graph": graph})
    r = Run(cfg, tmp_path)
    prep = r.prepare()
    with executor(cfg.compute) as pool:
        result = r.slam(prep, pool)
        r.evaluation(prep, result, pool, r.corrected(prep, result))
    return r.evaluated.dr.ate_rmse_m, r.evaluated.optimised.ate_rmse_m


@pytest.mark.parametrize("family", LEVELS)
def test_each_family_loses_most_of_its_drift(tmp_path, family):
    dr, optimised = _ate(tmp_path, family, LEVELS[family])
    assert optimised <= RATIO * dr, (family, dr, optimised)


def test_the_compass_assumption_fails_a_wandering_gyro(tmp_path):
    """Forced to a compass's model (deviation by heading about one offset, no walk), the
    gyro's bias walk is averaged into a turn of the whole survey."""
    _, chosen = _ate(tmp_path / "auto", "gyro")
    _, compass = _ate(tmp_path / "compass", "gyro", heading_model="compass")
    assert compass > 1.5 * chosen, (chosen, compass)

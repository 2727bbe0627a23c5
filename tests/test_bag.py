"""The BAG seabed grid: the reader against what independent readers found in the NAVO file,
its one-line errors, and the `bag` terrain family built on it (skipped without ../shared)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from bathyslam.config import config_from_dict
from bathyslam.errors import ConfigError, SurveyFormatError
from bathyslam.io.bag import read_bag
from bathyslam.sim.simulate import simulate
REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "real"
BAG = REAL / "JD211_public_Release_1-4_UTM.bag"
needs_bag = pytest.mark.skipif(not BAG.is_file(), reason="../shared/data/real is absent")
pytest.importorskip("h5py")


@needs_bag
def test_the_navo_grid_reads_as_independent_readers_found_it():
    grid = read_bag(BAG)
    assert grid.heights.shape == (1478, 1707)
    assert grid.resolution_m == 2.0
    assert np.isnan(grid.heights).mean() == pytest.approx(0.54, abs=0.01)
    assert -53.0 < np.nanmin(grid.heights) and np.nanmax(grid.heights) < -50.9
    assert (grid.x0, grid.y0) == pytest.approx((620153.87, 7243549.91), abs=0.01)


def test_files_that_are_not_bag_grids_are_one_line(tmp_path):
    h5py = pytest.importorskip("h5py")
    junk = tmp_path / "junk.bag"
    junk.write_bytes(b"\x89HDF\r\n" + b"\0" * 100)
    other = tmp_path / "other.bag"
    with h5py.File(other, "w") as f:
        f["data"] = np.zeros((3, 3))
    for path, message in ((tmp_path / "missing.bag", "not found"),
                          (junk, "not a readable HDF5"), (other, "not a BAG grid")):
        with pytest.raises(SurveyFormatError, match=message) as err:
            read_bag(path)
        assert str(path) in str(err.value) and "\n" not in str(err.value)


def _bag_config(**trajectory):
    return config_from_dict({"simulation": {"preset": "bag", "terrain": {"grid_path": str(BAG)},
                                            "trajectory": trajectory},
                             "submaps": {"keyframe_spacing_m": 40.0, "crop_half_size_m": 80.0}})


@needs_bag
def test_the_bag_family_puts_a_survey_on_the_real_seabed():
    cfg = _bag_config(n_lines=2, line_length_m=300.0, cross_line_headings_deg=[])
    result = simulate(cfg.simulation, 1)
    p = result.truth.poses[:, :2, 3]
    assert result.terrain.covers(p[:, 0], p[:, 1]).all()
    grid = read_bag(BAG)
    assert result.terrain.heights.shape == grid.heights.shape
    measured = result.terrain.measured
    np.testing.assert_array_equal(result.terrain.heights[measured], grid.heights[measured])


@needs_bag
def test_a_survey_that_leaves_the_grid_or_has_none_is_one_line():
    cfg = _bag_config(line_length_m=3000.0)
    with pytest.raises(ConfigError, match="leaves the data of .*shorten line_length_m"):
        simulate(cfg.simulation, 1)
    with pytest.raises(ConfigError, match="bag preset needs terrain.grid_path"):
        config_from_dict({"simulation": {"preset": "bag"}, "submaps": {
            "keyframe_spacing_m": 40.0, "crop_half_size_m": 80.0}})

"""The scales "auto" sets from a survey's geometry: the paper's two regimes for d and the
keyframe spacing, NOAA's cell by depth coarsened to the sounding spacing, and GPS time's
leap seconds by date."""

from __future__ import annotations

import numpy as np
import pytest

from bathyslam.clock import adjusted_gps_time, gps_minus_utc_s
from bathyslam.config import config_from_dict
from bathyslam.scales import SwathGeometry, for_survey, grid_cell, round_125, submap_scales


def geometry(depth, swath=100.0, across=0.1, along=0.1, beams=1000.0):
    return SwathGeometry(depth_m=depth, swath_m=swath, across_m=across, along_m=along,
                         beams=beams)


def test_round_125():
    assert [round_125(x) for x in (0.3, 1.0, 1.9, 2.0, 4.99, 7.0, 2384.0)] == \
        [0.2, 1.0, 1.0, 2.0, 2.0, 5.0, 2000.0]


def test_the_papers_regimes_and_a_ship_kilometres_deep():
    assert submap_scales(geometry(10.0, swath=35.0)) == ("shallow", 10.0, 5.0)
    assert submap_scales(geometry(60.0, swath=215.0)) == ("deep", 100.0, 50.0)
    assert submap_scales(geometry(4000.0, swath=4800.0)) == ("deep", 2000.0, 1000.0)
    assert submap_scales(geometry(float("nan"))) == ("shallow", 10.0, 5.0)


@pytest.mark.parametrize("depth, cell", [(5.0, 1.0), (20.0, 1.0), (30.0, 2.0), (40.0, 2.0),
                                         (60.0, 4.0), (150.0, 8.0), (4000.0, 256.0)])
def test_noaa_resolution_by_depth(depth, cell):
    """1 m to 20 m depth, 2 m to 40 m, 4 m to 80 m, doubling (NOAA HSSD)."""
    assert grid_cell(geometry(depth)) == cell


def test_the_cell_doubles_until_the_soundings_fill_it():
    """Spacing: the square root of the area per sounding (swath x ping spacing / beams)."""
    belgica = geometry(10.0, swath=35.0, along=1.72, beams=512)
    assert belgica.spacing_m == pytest.approx(0.343, abs=1e-3) and grid_cell(belgica) == 1.0
    assert grid_cell(geometry(10.0, swath=35.0, along=10.0, beams=100)) == 4.0  # 1.87 m apart
    assert grid_cell(geometry(10.0, across=0.7, along=float("nan"))) == 2.0  # beams only
    assert grid_cell(geometry(4000.0, swath=4800.0, along=30.0, beams=290)) == 256.0


def test_auto_scales_follow_the_survey_and_explicit_ones_stay(tiny_clean):
    survey = tiny_clean["shallow"].survey
    cfg, line = for_survey(config_from_dict({}), survey)
    assert (cfg.submaps.crop_half_size_m, cfg.submaps.keyframe_spacing_m) == (10.0, 5.0)
    assert cfg.mapping.grid_cell_m == 1.0 and cfg.scales_resolved
    assert line.startswith("survey scales:") and "shallow" in line
    fixed, _ = for_survey(config_from_dict({"submaps": {"crop_half_size_m": 20.0}}), survey)
    assert fixed.submaps.crop_half_size_m == 20.0 and fixed.submaps.keyframe_spacing_m == 5.0
    done, line = for_survey(cfg, survey)
    assert done == cfg and line is None


def test_gps_time_carries_the_leap_seconds_of_its_date():
    """13 s in 1999, 17 s through 2016, 18 s from 2017-01-01 (IERS Bulletin C)."""
    t = np.array([919_265_202.0, 1_483_228_799.0, 1_483_228_800.0, 1_577_836_800.0])
    assert gps_minus_utc_s(t).tolist() == [13.0, 17.0, 18.0, 18.0]
    assert adjusted_gps_time(t[:1])[0] == pytest.approx(919_265_202.0 - 315_964_800 + 13 - 1e9)

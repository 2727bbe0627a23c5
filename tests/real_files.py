"""The real vendor cut-outs in ../shared/data/real (tests skip when the folder is absent) and
what independent readers found in each (its README), shared by the tests that read them."""

from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
REAL = ROOT.parent / "shared" / "data" / "real"
needs_real = pytest.mark.skipif(not REAL.is_dir(), reason="../shared/data/real is absent")

# what independent readers found in each file (its README), and what bathyslam keeps (the
# soundings) and withholds (those the file flags)
FILES = {
    "GSF3_08_test_file.gsf": dict(fmt="gsf", datagrams=8, soundings=2369, withheld=1087,
                                  lat=8.7115, lon=167.4759, epsg=32658, span=64.4,
                                  depth=(3850, 4310), start="2016-03-23T18:55:53"),
    "0077_20221109_123655_Belgica.all": dict(fmt="kongsberg_all", datagrams=9, soundings=9 * 256,
                                             withheld=0, lat=51.3685, lon=3.1392, epsg=32631,
                                             span=4.1, depth=(10, 20), start="2022-11-09T12:36:56",
                                             order="little-endian"),
    "OS01_sample.kmall": dict(fmt="kmall", datagrams=6, soundings=2294, withheld=666,
                              lat=51.2396, lon=2.9222, epsg=32631, span=1.2, depth=(3, 7),
                              start="2025-11-27"),  # README gives no time: the day
    "0009_150708_R2Testing_0001.xtf": dict(fmt="xtf", datagrams=923, soundings=923 * 256,
                                           withheld=0, lat=37.7568, lon=-122.3775, epsg=32610,
                                           span=48.1, depth=(8, 12), start="2015-07-08T23:52:15"),
    "mbf_em300raw.mb56": dict(fmt="kongsberg_all", datagrams=67, soundings=7537, withheld=0,
                              lat=27.7594, lon=-82.6328, epsg=32617, span=4.4, depth=(3, 6),
                              start="1999-02-17T15:26:42", order="big-endian"),
}

"""Soundings where the Earth has them: every real file's soundings against an independent
placement, a geodesic (pyproj `Geod.fwd`) from the ping's own fix along its true heading,
projected into the survey's CRS; and the vendor clocks (XTF navigation sub-seconds)."""

from __future__ import annotations

import numpy as np
import pytest
from real_files import FILES, REAL, needs_real

import bathyslam.io.swath as swath
from bathyslam.geometry import euler_to_matrix
from bathyslam.io import open_path


def _captured(monkeypatch, path):
    """The survey of a real file and the reader's swaths before georeferencing."""
    seen = []
    real = swath.swaths_to_survey

    def capture(sw, **kwargs):
        seen.append(sw)
        return real(sw, **kwargs)

    for module in ("gsf", "kongsberg_all", "kmall", "xtf"):
        monkeypatch.setattr(f"bathyslam.io.{module}.swaths_to_survey", capture)
    survey = open_path(path)
    return survey, seen[0]


def geodesic_placement(sw: swath.Swaths, crs: str) -> tuple[np.ndarray, ...]:
    """Projected easting and northing of every kept sounding and its plan distance from the
    ping, by a geodesic from the ping's fix along the true heading plus the beam's bearing
    off it, on the WGS84 ellipsoid. The fix is lat/lon interpolated in time, or for pings
    past the ends a straight line fitted to the last 2 s of fixes."""
    from pyproj import Geod, Transformer

    order = np.argsort(sw.fix_time_s, kind="stable")
    ft = sw.fix_time_s[order]
    sel = swath.Selection.of(sw, ft, "test")
    t = np.repeat(sw.time_s[sel.ping], sel.counts)
    lat = _fix_at(t, ft, sw.fix_lat_deg[order])
    lon = _fix_at(t, ft, np.degrees(np.unwrap(np.radians(sw.fix_lon_deg[order]))))
    forward, starboard = sw.along_m[sel.source], sw.across_m[sel.source]
    if sw.roll_deg is not None:  # raw beams: level them with the ping's roll and pitch
        ping = np.repeat(sel.ping, sel.counts)
        R = euler_to_matrix(np.radians(sw.roll_deg[ping]), -np.radians(sw.pitch_deg[ping]),
                            np.zeros(len(ping)))
        level = np.einsum("nij,nj->ni", R, np.column_stack(
            [forward, -starboard, -sw.depth_m[sel.source]]))
        forward, starboard = level[:, 0], -level[:, 1]
    heading = np.repeat(sw.heading_deg[sel.ping], sel.counts)
    azimuth = heading + np.degrees(np.arctan2(starboard, forward))
    distance = np.hypot(forward, starboard)
    lon2, lat2, _ = Geod(ellps="WGS84").fwd(lon, lat, azimuth, distance)
    e, n = Transformer.from_crs("EPSG:4326", crs, always_xy=True).transform(lon2, lat2)
    return np.asarray(e), np.asarray(n), distance


def _fix_at(t: np.ndarray, ft: np.ndarray, fv: np.ndarray) -> np.ndarray:
    out = np.interp(t, ft, fv)
    for end, near in ((t < ft[0], ft <= ft[0] + 2.0), (t > ft[-1], ft >= ft[-1] - 2.0)):
        if end.any() and near.sum() > 1:
            out[end] = np.polyval(np.polyfit(ft[near] - ft[0], fv[near], 1), t[end] - ft[0])
    return out


@needs_real
@pytest.mark.parametrize("name", sorted(FILES))
def test_soundings_land_where_a_geodesic_from_the_fix_puts_them(monkeypatch, name):
    """Plan error median <= 0.2 m and p99 <= 1 m on every real file, the deep GSF's outer
    beams (3-4 km from nadir) included; without the grid convergence and scale they were
    19.8 m off there."""
    survey, sw = _captured(monkeypatch, REAL / name)
    world = survey.world_soundings(survey.provided_poses)
    e0, n0 = survey.meta["origin_m"]
    e, n, distance = geodesic_placement(sw, survey.meta["crs"])
    error = np.hypot(world[:, 0] + e0 - e, world[:, 1] + n0 - n)
    assert np.median(error) <= 0.2 and np.percentile(error, 99) <= 1.0
    outer = distance > np.percentile(distance, 90)
    assert np.percentile(error[outer], 99) <= 1.0


@needs_real
def test_the_deep_gsf_needs_the_convergence_and_the_scale():
    """GSF3_08 lies 2.5 deg east of UTM 58's central meridian (165 E): convergence 0.375 deg,
    scale 1.0005, both stated in the survey's meta."""
    s = open_path(REAL / "GSF3_08_test_file.gsf")
    assert s.meta["grid_convergence_deg"][0] == pytest.approx(0.375, abs=0.002)
    assert s.meta["grid_scale"][0] == pytest.approx(1.00052, abs=1e-5)


@needs_real
def test_xtf_navigation_fixes_of_one_second_spread_over_it(monkeypatch):
    """The navigation's sub-second field is in 0.1 ms: the fixes of a second spread over it
    (read as microseconds they all fell in its first 10 ms, and positions stepped)."""
    _, sw = _captured(monkeypatch, REAL / "0009_150708_R2Testing_0001.xtf")
    fraction = np.sort(sw.fix_time_s) % 1.0
    assert fraction.max() > 0.9 and np.median(fraction) == pytest.approx(0.5, abs=0.15)
    gaps = np.diff(np.sort(sw.fix_time_s))
    assert np.percentile(gaps, 90) < 0.2  # 25 fixes a second, none a second apart


def test_line_files_across_a_utm_zone_boundary_share_the_first_files_crs(tmp_path, tiny_deep):
    """Two GSF lines either side of 6 E: the second on its own would be UTM 32; merged, both
    are placed in the first's UTM 31, each ping where its own fix is in that zone."""
    pytest.importorskip("GSFU")
    from pyproj import Transformer

    from bathyslam.crs import Georef
    from bathyslam.io.gsf import write_gsf

    survey = tiny_deep.survey
    georef = Georef.for_fixes(np.array([51.0]), np.array([5.99]))
    assert georef.crs == "EPSG:32631"
    halves = np.array_split(np.arange(survey.n_pings), 2)
    files = []
    for k, pings in enumerate(halves):
        poses = tiny_deep.truth.poses[pings].copy()
        poses[:, 0, 3] += 2000.0 * k  # the second line 2 km east: past 6 E
        files.append(write_gsf(tmp_path / f"line{k}.gsf", survey.ping_subset(pings), poses,
                               georef))
    alone = open_path(files[1])
    assert alone.meta["crs"] == "EPSG:32632"
    merged = open_path(tmp_path)
    assert merged.meta["crs"] == "EPSG:32631" and merged.n_pings == survey.n_pings
    to31 = Transformer.from_crs("EPSG:32632", "EPSG:32631", always_xy=True)
    x, y = alone.provided_poses[:, 0, 3] + alone.meta["origin_m"][0], \
        alone.provided_poses[:, 1, 3] + alone.meta["origin_m"][1]
    e, n = to31.transform(x, y)
    second = merged.ping_file == 1
    got = merged.provided_poses[second, :2, 3] + np.array(merged.meta["origin_m"])
    assert np.abs(got - np.column_stack([e, n])).max() < 1e-3

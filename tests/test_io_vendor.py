"""Vendor survey files: the real cut-outs in ../shared/data/real (skipped when absent), the
frame convention of levelled swaths, and one-line errors on damaged files."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bathyslam.errors import SurveyFormatError
from bathyslam.io import detect_format, open_path
from bathyslam.io.swath import Swaths, swaths_to_survey

from real_files import FILES, REAL, ROOT, needs_real


def _depths(survey) -> np.ndarray:
    return -survey.world_soundings(survey.provided_poses)[:, 2]


@needs_real
@pytest.mark.parametrize("name", sorted(FILES))
def test_real_files_read_as_independent_readers_found(name):
    want = FILES[name]
    path = REAL / name
    assert detect_format(path) == want["fmt"]
    s = open_path(path)
    assert s.meta["depth_datagrams"] == want["datagrams"]
    assert s.n_soundings == want["soundings"]
    withheld = 0 if s.withheld is None else len(s.withheld.ping)
    assert sum(v for k, v in s.meta["dropped"].items()) == 0 and withheld == want["withheld"]
    origin = s.meta["origin_wgs84"]
    assert abs(origin["lat_deg"] - want["lat"]) < 1e-4
    assert abs(origin["lon_deg"] - want["lon"]) < 1e-4
    assert s.meta["crs"] == f"EPSG:{want['epsg']}"
    assert s.ping_time_s[-1] - s.ping_time_s[0] == pytest.approx(want["span"], abs=0.1)
    start = np.datetime64(want["start"], "ms").astype(np.int64) / 1e3
    assert s.ping_time_s[0] == pytest.approx(start, abs=2.5 if "T" in want["start"] else 86400)
    depth = _depths(s)
    assert want["depth"][0] <= depth.min() and depth.max() <= want["depth"][1]
    if "order" in want:
        assert s.meta["byte_order"] == want["order"]
    assert np.abs(s.provided_poses[:, :2, 3]).max() < 1e4  # the local frame, not raw UTM


@needs_real
def test_real_xtf_r2sonic_pings_are_flat_once_rolled():
    """923 R2Sonic pings x 256 beams over 48 s, ~10.5 m deep, ~32 m of track (its README);
    the sonar's roll goes into the pose: each ping's seabed is then level across the track
    (with the roll sign reversed the across-track slopes spread 20 times wider)."""
    from bathyslam.geometry import track_length

    path = REAL / "0009_150708_R2Testing_0001.xtf"
    assert detect_format(path) == "xtf"
    s = open_path(path)
    assert s.n_pings == 923 and s.n_soundings == 923 * 256
    assert s.ping_time_s[-1] - s.ping_time_s[0] == pytest.approx(48, abs=0.5)
    assert track_length(s.provided_poses[:, :3, 3]) == pytest.approx(32, abs=3)
    depth = _depths(s)
    assert np.median(depth) == pytest.approx(10.5, abs=0.3)
    ping = s.ping_index()
    slopes = []
    for k in range(0, s.n_pings, 7):
        m = ping == k
        slopes.append(np.polyfit(s.soundings[m, 1], depth[m], 1)[0])
    assert np.std(slopes) < 0.005  # 0.0026 measured; 0.06 with roll reversed, 0.03 without
    assert s.meta["crs"] == "EPSG:32610" and not s.meta["levelled_soundings"]


def test_a_rolled_sonar_sees_a_flat_bed_flat():
    """Raw beams (angles across the array) of a sonar rolled port-up by 10 deg over a flat bed
    20 m down: with the roll in the pose, every sounding lands at -20 m."""
    roll = np.radians(10.0)
    angles = np.radians(np.linspace(-60, 60, 41))  # across the array, starboard positive
    level = angles - roll  # port up: the keel, and the array's normal, swing to port
    rng = 20.0 / np.cos(level)
    n = len(angles)
    sw = Swaths(time_s=np.array([0.0]), offsets=np.array([0, n]), along_m=np.zeros(n),
                across_m=rng * np.sin(angles), depth_m=rng * np.cos(angles),
                heading_deg=np.array([37.0]), ref_up_m=np.zeros(1), fix_time_s=np.array([0.0]),
                fix_lat_deg=np.array([51.0]), fix_lon_deg=np.array([3.0]),
                roll_deg=np.array([10.0]), pitch_deg=np.array([0.0]))
    s = swaths_to_survey(sw, path="rolled", source="test", vertical_reference="test")
    assert np.allclose(s.world_soundings(s.provided_poses)[:, 2], -20.0)


def test_levelled_soundings_stay_flat_whatever_the_heading():
    """A flat bed 20 m down, seen on pings heading every way: one depth in the world frame,
    and across-track starboard lands to the right of the track."""
    n, beams = 12, 33
    across = np.tile(np.linspace(-30, 30, beams), n)
    heading = np.linspace(0, 330, n)
    sw = Swaths(time_s=np.arange(n, dtype=float), offsets=np.arange(n + 1) * beams,
                along_m=np.zeros(n * beams), across_m=across, depth_m=np.full(n * beams, 20.5),
                heading_deg=heading, ref_up_m=np.full(n, 0.5), fix_time_s=np.arange(n, dtype=float),
                fix_lat_deg=np.full(n, 51.0), fix_lon_deg=np.full(n, 3.0))
    s = swaths_to_survey(sw, path="flat", source="test", vertical_reference="test")
    world = s.world_soundings(s.provided_poses)
    assert np.allclose(world[:, 2], -20.0)
    east_of_track = world[beams - 1, 0] - s.provided_poses[0, 0,
                                                           3]  # heading north: starboard = east
    assert east_of_track == pytest.approx(30.0 * 0.99960, abs=2e-3)  # UTM 31N's scale at 3 E


@needs_real
@pytest.mark.parametrize("name, config", [("OS01_sample.kmall", "vendor_shallow.yaml"),
                                          ("mbf_em300raw.mb56", "vendor_shallow.yaml"),
                                          ("0077_20221109_123655_Belgica.all",
                                           "vendor_shallow.yaml"),
                                          ("0009_150708_R2Testing_0001.xtf", "vendor_shallow.yaml"),
                                          ("GSF3_08_test_file.gsf", "vendor_deep.yaml")])
def test_run_on_a_real_file_writes_georeferenced_products(tmp_path, name, config):
    import laspy
    import rasterio
    from pyproj import Transformer

    out = subprocess.run([sys.executable, "-m", "bathyslam", "run", str(ROOT / "configs" / config),
                          "-o", str(tmp_path / "run"), "--no-viz",
                          "--set", f"dataset.path={REAL / name}"],
                         capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    want = FILES[name]
    east, north = Transformer.from_crs("EPSG:4326", f"EPSG:{want['epsg']}", always_xy=True) \
        .transform(want["lon"], want["lat"])
    report = json.loads((tmp_path / "run" / "report.json").read_text())
    assert report["survey"]["crs"] == f"EPSG:{want['epsg']}"
    for tif in ("map_before.tif", "map_after.tif"):
        with rasterio.open(tmp_path / "run" / tif) as src:
            assert src.crs.to_epsg() == want["epsg"] and src.count == 3 and src.nodata == -9999
            b = src.bounds
            assert b.left - 50 <= east <= b.right + 50 and b.bottom - 50 <= north <= b.top + 50
            depth = src.read(1, masked=True)
            assert want["depth"][0] - 1 <= depth.min() and depth.max() <= want["depth"][1] + 1
    las = laspy.read(tmp_path / "run" / "soundings_after.laz")
    assert las.header.parse_crs().sub_crs_list[0].to_epsg() == want["epsg"]
    assert las.header.point_count == want["soundings"] + want["withheld"]
    assert (las.withheld == 1).sum() == want["withheld"]  # the file's flags, kept withheld
    ply = (tmp_path / "run" / "map_after.ply").read_bytes()[:400]
    assert f"comment crs EPSG:{want['epsg']}".encode() in ply
    assert abs(np.median(las.x) - east) < 3000 and abs(np.median(las.y) - north) < 3000
    pings = report["survey"]["pings"]
    seen = np.unique(las.ping[las.withheld == 0])
    assert seen.max() < pings and len(seen) == pings - report["survey"]["empty_pings"]


def _damaged(data: bytes, cut: int, flips: list[tuple[int, int]]) -> bytes:
    out = bytearray(data[: max(cut, 0)] if cut < len(data) else data)
    for where, value in flips:
        if out:
            out[where % len(out)] = value
    return bytes(out)


@needs_real
@pytest.mark.parametrize("name", ["0077_20221109_123655_Belgica.all", "mbf_em300raw.mb56",
                                  "OS01_sample.kmall", "GSF3_08_test_file.gsf",
                                  "0009_150708_R2Testing_0001.xtf"])
@settings(max_examples=25, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_damaged_vendor_files_are_one_line_errors(tmp_path, name, data):
    raw = (REAL / name).read_bytes()
    cut = data.draw(st.integers(0, len(raw)))
    flips = data.draw(st.lists(st.tuples(st.integers(0, len(raw)), st.integers(0, 255)),
                               max_size=4))
    path = tmp_path / name
    path.write_bytes(_damaged(raw, cut, flips))
    try:
        survey = open_path(path)
    except SurveyFormatError as err:
        assert "\n" not in str(err) and str(path) in str(err)
    else:
        assert plausible(survey), name  # accepted: then nothing absurd in it


def plausible(s) -> bool:
    """A survey no reader gate should let through otherwise: depths a seabed can have, no
    day-long silence, no platform faster than 50 m/s."""
    from bathyslam.geometry import track_length

    if not s.n_soundings:
        return True
    depth = -s.world_soundings(s.provided_poses)[:, 2]
    span = float(s.ping_time_s[-1] - s.ping_time_s[0])
    track = track_length(s.provided_poses[:, :3, 3])
    return bool(-200 < depth.min() and depth.max() < 12_100 and span < 86_400
                and track <= 50.0 * span + 200.0)


def test_a_simulated_survey_round_trips_through_gsf_line_files(tmp_path):
    """`simulate --format gsf` writes two line files; `run` on their folder merges them in time
    order, reads the soundings back where the navigation put them, and writes products in the
    files' CRS with each line as a LAZ point source."""
    import laspy

    from test_cli import tiny_yaml

    cfg = tiny_yaml(tmp_path)
    sim = tmp_path / "sim"
    out = subprocess.run([sys.executable, "-m", "bathyslam", "simulate", str(cfg), "-o", str(sim),
                          "--format", "gsf"], capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    assert sorted(p.name for p in sim.glob("*.gsf")) == ["tiny_line1.gsf", "tiny_line2.gsf"]
    s = open_path(sim)
    assert s.meta["crs"] == "EPSG:32631" and s.meta["source"].startswith("2 files")
    assert np.all(np.diff(s.ping_time_s) > 0) and set(np.unique(s.ping_file)) == {0, 1}
    from bathyslam.io.native import read_survey

    truth = read_survey(sim / "truth")
    assert s.n_pings == truth.n_pings and s.n_soundings == truth.n_soundings
    run = tmp_path / "run"
    out = subprocess.run([sys.executable, "-m", "bathyslam", "run", str(cfg), "-o", str(run),
                          "--no-viz", "--set", "dataset.format=auto", "--set",
                          f"dataset.path={sim}",
                          "--set", f"dataset.truth={sim / 'truth'}"],
                         capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    report = json.loads((run / "report.json").read_text())
    assert report["survey"]["crs"] == "EPSG:32631"
    assert report["evaluation"]["dr"]["ate_rmse_m"] < 2.0  # the truth lines up
    las = laspy.read(run / "soundings_after.laz")
    assert set(np.unique(las.point_source_id)) == {1, 2}
    assert las.header.parse_crs().sub_crs_list[0].to_epsg() == 32631
    # `export` writes the products again, here reprojected to web Mercator
    import rasterio
    from pyproj import Transformer

    out = subprocess.run([sys.executable, "-m", "bathyslam", "export", str(run), "--crs", "3857"],
                         capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    x, y = Transformer.from_crs("EPSG:4326", "EPSG:3857", always_xy=True).transform(3.14, 51.37)
    with rasterio.open(run / "map_after.tif") as src:
        b = src.bounds
        assert src.crs.to_epsg() == 3857 and b.left - 300 < x < b.right + 300
        assert b.bottom - 300 < y < b.top + 300
    crs = laspy.read(run / "soundings_after.laz").header.parse_crs()
    assert crs.sub_crs_list[0].to_epsg() == 3857


def test_gsf_keeps_the_soundings_where_the_navigation_put_them(tmp_path, tiny_clean):
    from bathyslam.crs import Georef
    from bathyslam.io.gsf import read_gsf, write_gsf

    s = tiny_clean["shallow"].survey.ping_subset(np.arange(60))
    s = _posix_times(s)
    georef = Georef.for_fixes(np.array([51.37]), np.array([3.14]))
    poses = tiny_clean["shallow"].truth.poses[:60]
    path = write_gsf(tmp_path / "a.gsf", s, poses, georef)
    back = read_gsf(path, crs=georef.crs)
    shift = np.array(back.meta["origin_m"]) - np.array(georef.origin_m)
    a = s.world_soundings(poses)
    b = back.world_soundings(back.provided_poses)
    b[:, :2] += shift
    assert back.n_soundings == s.n_soundings
    assert np.abs(a - b).max() < 0.02  # GSF keeps 1 cm across/along, 1 mm depth, 1e-7 deg


def _posix_times(s):
    """The survey with POSIX-like ping times (GSF stores seconds since 1970)."""
    from dataclasses import replace

    return replace(s, ping_time_s=s.ping_time_s + 1.6e9)


@needs_real
def test_info_json_reports_crs_and_origin():
    out = subprocess.run([sys.executable, "-m", "bathyslam", "info",
                          str(REAL / "mbf_em300raw.mb56"),
                          "--json"], capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    info = json.loads(out.stdout)
    assert info["pings"] == 67 and info["crs"] == "EPSG:32617"
    assert info["origin_wgs84"]["lat_deg"] == pytest.approx(27.7594, abs=1e-4)
    assert info["origin_wgs84"]["lon_deg"] == pytest.approx(-82.6328, abs=1e-4)
    assert info["byte_order"] == "big-endian"


def test_export_of_what_is_not_a_run_is_one_line(tmp_path):
    out = subprocess.run([sys.executable, "-m", "bathyslam", "export", str(tmp_path)],
                         capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 2 and "not a finished bathyslam run" in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1


def test_projected_surveys_move_to_a_local_frame_with_their_crs():
    """.cereal and tables carry projected coordinates: a large first position becomes the
    origin, and `dataset.crs` labels them (what GeoTIFF and LAZ then carry)."""
    from bathyslam.geometry import make_poses
    from bathyslam.io import localise
    from bathyslam.survey import Survey

    n = 5
    xyz = np.column_stack([500_000.4 + np.arange(n), np.full(n, 5_690_000.6), np.full(n, -3.0)])
    s = Survey(ping_time_s=np.arange(n, dtype=float), soundings=np.zeros((n, 3)),
               ping_offsets=np.arange(n + 1),
               provided_poses=make_poses(np.repeat(np.eye(3)[None], n, 0), xyz))
    local = localise(s, "EPSG:32631")
    assert local.meta["origin_m"] == [500_000.0, 5_690_001.0] and local.meta["crs"] == "EPSG:32631"
    assert np.allclose(local.provided_poses[:, :2, 3] + [500_000.0, 5_690_001.0], xyz[:, :2])
    assert local.meta["origin_wgs84"]["lat_deg"] == pytest.approx(51.36, abs=0.01)
    assert localise(s).meta["crs"] is None  # auto: a projected frame nobody named
    small = Survey(ping_time_s=s.ping_time_s, soundings=s.soundings, ping_offsets=s.ping_offsets,
                   provided_poses=make_poses(np.repeat(np.eye(3)[None], n, 0), xyz - xyz[0]))
    assert localise(small).meta["origin_m"] == [0.0, 0.0]  # already local: left alone


@needs_real
@pytest.mark.parametrize("name, order", [("mbf_em300raw.mb56", ">"),
                                         ("0077_20221109_123655_Belgica.all", "<")])
def test_a_flipped_byte_in_a_depth_datagram_fails_its_checksum(tmp_path, name, order):
    """23 flipped bytes in the .mb56 once read as depths to 67 km; the datagram's checksum
    names the damage instead."""
    raw = bytearray((REAL / name).read_bytes())
    offset = 0
    while chr(raw[offset + 5]) not in "XD":  # the first depth datagram
        offset += 4 + int.from_bytes(raw[offset:offset + 4], "big" if order == ">" else "little")
    raw[offset + 40] ^= 0x5A
    damaged = tmp_path / name
    damaged.write_bytes(bytes(raw))
    with pytest.raises(SurveyFormatError, match=f"byte {offset}: '.' datagram checksum"):
        open_path(damaged)

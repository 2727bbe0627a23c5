"""What a hydrographer hands in, from a YAML naming only the data: on every real file the run
chooses its scales and says so, says why it found no loops, and writes a filled COG grid, a
LAZ with class 40 and its vertical CRS, and the navigation back out (GeoJSON, CSV)."""

from __future__ import annotations

import csv
import hashlib
import json
import subprocess
import sys

import numpy as np
import pytest
from real_files import FILES, REAL, ROOT, needs_real


def run_only_the_data(tmp_path, name):
    cfg = tmp_path / "only.yaml"
    cfg.write_text(f"dataset:\n  path: {REAL / name}\n")
    out = subprocess.run([sys.executable, "-m", "bathyslam", "run", str(cfg), "-o",
                          str(tmp_path / "run"), "--no-viz"], capture_output=True, text=True,
                         cwd=ROOT)
    return out, tmp_path / "run"


@needs_real
@pytest.mark.parametrize("name", sorted(FILES))
def test_a_yaml_naming_only_the_file_runs_and_delivers(tmp_path, name):
    import laspy
    import rasterio
    from scipy.spatial import cKDTree

    from bathyslam.io import open_path
    from bathyslam.products import grid_depth

    out, run = run_only_the_data(tmp_path, name)
    assert out.returncode == 0, out.stderr
    text = " ".join(out.stdout.split())
    assert "survey scales:" in text and "no loops:" in text
    report = json.loads((run / "report.json").read_text())
    products = report["stages"]["mapping"]["products"]
    cell = products["grid_cell_m"]
    # the grid: at least 1.5 soundings' median spacing (nearest neighbour in plan), filled
    survey = open_path(REAL / name)
    world = survey.world_soundings(survey.provided_poses)
    spacing = np.median(cKDTree(world[:, :2]).query(world[:, :2], k=2)[0][:, 1])
    assert cell >= 1.5 * spacing
    assert grid_depth(world, cell, (0.0, 0.0)).filled() >= 0.4  # GSF3_08: 8 pings fanned: 0.49
    with rasterio.open(run / "map_after.tif") as tif:
        assert tif.tags(ns="IMAGE_STRUCTURE")["LAYOUT"] == "COG"
        assert tif.res == (cell, cell) and tif.crs.to_epsg() == FILES[name]["epsg"]
        assert tif.descriptions[0].startswith("depth (m, positive down, re ")
        assert tif.units[0] == "metre" and tif.tags()["vertical"] == "depth"
        assert tif.read(3, masked=True).sum() == survey.n_soundings  # no withheld one
        depth = tif.read(1, masked=True)
        lo, hi = FILES[name]["depth"]
        assert lo - 1 <= depth.min() and depth.max() <= hi + 1
    # the BAG: GDAL's driver and our ONS reader agree with the GeoTIFF, uncertainty declared
    from bathyslam.io.bag import read_bag

    assert "map_after.bag" in products["files"]
    with rasterio.open(run / "map_after.bag") as bag:
        assert bag.driver == "BAG" and bag.descriptions == ("elevation", "uncertainty")
        assert "rawStdDev" in bag.tags(ns="xml:BAG")["xml:BAG"]
    with rasterio.open(run / "map_after.tif") as tif:
        depth = tif.read(1, masked=True).filled(np.nan)
    elevation = read_bag(run / "map_after.bag").heights[::-1]  # rows south to north
    assert np.array_equal(np.isnan(elevation), np.isnan(depth))
    assert np.nanmax(np.abs(elevation + depth)) < 1e-3
    las = laspy.read(run / "soundings_after.laz")
    assert las.header.version.minor == 4 and set(np.unique(las.classification)) == {40}
    # the file's flagged soundings: kept, withheld, with their reason and beam number
    held = las.withheld == 1
    assert held.sum() == FILES[name]["withheld"] == (las.withheld_reason > 0).sum()
    assert las.header.point_count == survey.n_soundings + held.sum()
    assert las.beam.min() >= 0 and np.array_equal(np.sort(las.ping[~held]), las.ping[~held])
    crs = las.header.parse_crs()
    assert [a.direction for a in crs.axis_info] == ["east", "north", "down"]
    assert lo - 1 <= las.z.min() and las.z.max() <= hi + 1  # depths, positive down
    # GPS time: GPS seconds less 1e9, ahead of UTC by the leap seconds of the file's year
    leap = {1999: 13, 2015: 17, 2016: 17, 2022: 18, 2025: 18}[int(FILES[name]["start"][:4])]
    first_ping = survey.ping_time_s[0]
    assert las.gps_time.min() == pytest.approx(first_ping - 315_964_800 + leap - 1e9, abs=1e-3)
    # the navigation back out: the GeoJSON track starts at the first ping's own fix
    track = json.loads((run / "track_after.geojson").read_text())
    first = track["features"][0]["geometry"]["coordinates"][0]
    assert track["type"] == "FeatureCollection" and "crs" not in track
    lat, lon = survey.meta["origin_wgs84"]["lat_deg"], survey.meta["origin_wgs84"]["lon_deg"]
    assert first == pytest.approx([lon, lat], abs=1e-7)
    with open(run / "navigation_after.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == survey.n_pings and rows[0]["time_utc"].endswith("Z")
    assert float(rows[0]["lat_deg"]) == pytest.approx(lat, abs=1e-7)
    assert all(float(r["correction_east_m"]) == 0.0 for r in rows)  # no loop: nothing moved


@needs_real
def test_export_writes_a_geographic_grid_and_fails_whole(tmp_path):
    """`export --crs EPSG:4326 --cell 0.5`: a COG in degrees with cells 0.5 m on the ground
    and the LAZ in degrees; under a file size limit the LAZ fails, one line and exit 2,
    and the products already there stay byte for byte."""
    import resource

    import laspy
    import rasterio

    out, run = run_only_the_data(tmp_path, "0009_150708_R2Testing_0001.xtf")
    assert out.returncode == 0, out.stderr
    export = [sys.executable, "-m", "bathyslam", "export", str(run)]
    done = subprocess.run([*export, "--crs", "EPSG:4326", "--cell", "0.5"], capture_output=True,
                          text=True, cwd=ROOT)
    assert done.returncode == 0, done.stderr
    with rasterio.open(run / "map_after.tif") as tif:
        assert tif.crs.to_epsg() == 4326 and tif.tags(ns="IMAGE_STRUCTURE")["LAYOUT"] == "COG"
        lat = (tif.bounds.top + tif.bounds.bottom) / 2
        ground = (tif.res[0] * 111_320 * np.cos(np.radians(lat)), tif.res[1] * 110_990)
        assert ground == pytest.approx((0.5, 0.5), rel=0.01)
    las = laspy.read(run / "soundings_after.laz")
    assert -122.38 < las.x.min() < las.x.max() < -122.37 and 37.75 < las.y.min() < 37.76
    with rasterio.open(run / "map_after.bag") as bag:
        assert bag.crs.is_geographic
    report = json.loads((run / "report.json").read_text())
    assert report["stages"]["mapping"]["products"]["crs"] == "EPSG:4326"  # says what it holds
    manifest = json.loads((run / "manifest.json").read_text())["files"]
    report_sha1 = hashlib.sha1((run / "report.json").read_bytes()).hexdigest()
    assert manifest["report.json"]["sha1"] == report_sha1
    again = subprocess.run([*export, "--crs", "EPSG:26910"], capture_output=True, text=True,
                           cwd=ROOT)  # from the PLY's own frame, not the last export's
    assert again.returncode == 0, again.stderr
    with rasterio.open(run / "map_after.tif") as tif:
        assert tif.crs.to_epsg() == 26910 and 554_700 < tif.bounds.left < 554_900
    before = {p.name: p.read_bytes() for p in run.iterdir() if p.suffix in (".tif", ".laz")}

    def small_files():
        resource.setrlimit(resource.RLIMIT_FSIZE, (200_000, 200_000))

    failed = subprocess.run([*export, "--cell", "0.25"], capture_output=True, text=True,
                            cwd=ROOT, preexec_fn=small_files)
    assert failed.returncode == 2 and failed.stderr.startswith("error: ")
    assert len(failed.stderr.strip().splitlines()) == 1, failed.stderr
    assert {p.name: p.read_bytes() for p in run.iterdir() if p.suffix in (".tif", ".laz")} == before
    assert not [p for p in run.iterdir() if p.name.startswith(".export")]


@needs_real
@pytest.mark.parametrize("name", sorted(FILES))
def test_info_says_what_mbinfo_says(name):
    """UTC start and end, lat/lon bounds holding the first fix, mean speed, headings (true),
    beams per ping, good / flagged shares and the vertical reference."""
    from bathyslam.io import open_path
    from bathyslam.summary import survey_summary

    want = FILES[name]
    s = survey_summary(open_path(REAL / name))
    start = np.datetime64(s["start_utc"].rstrip("Z")) - np.datetime64(want["start"])
    assert abs(start / np.timedelta64(1, "s")) < (2.5 if "T" in want["start"] else 86400)
    assert s["end_utc"] > s["start_utc"] and s["start_utc"].endswith("Z")
    assert s["lat_deg"][0] <= want["lat"] + 1e-4 and want["lat"] - 1e-4 <= s["lat_deg"][1]
    assert s["lon_deg"][0] <= want["lon"] + 1e-4 and want["lon"] - 1e-4 <= s["lon_deg"][1]
    assert 0 < s["mean_speed_mps"] < 10 and s["heading_deg"]["north"] == "true"
    assert s["beams_per_ping"][0] <= s["beams_per_ping"][1] <= s["beams_per_ping"][2]
    assert s["soundings_good_pct"] + s["soundings_flagged_pct"] <= 100.0 + 1e-9
    assert s["vertical_reference"] != "unknown"


@needs_real
def test_elevation_positive_up_when_asked(tmp_path):
    """`mapping.vertical: elevation`: the grid, the BAG and the LAZ all hold heights, the LAZ
    axis points up, and the band says so."""
    import laspy
    import rasterio

    cfg = tmp_path / "only.yaml"
    cfg.write_text(f"dataset:\n  path: {REAL / 'OS01_sample.kmall'}\nmapping:\n  vertical: "
                   f"elevation\n")
    out = subprocess.run([sys.executable, "-m", "bathyslam", "run", str(cfg), "-o",
                          str(tmp_path / "run"), "--no-viz"], capture_output=True, text=True,
                         cwd=ROOT)
    assert out.returncode == 0, out.stderr
    with rasterio.open(tmp_path / "run" / "map_after.tif") as tif:
        assert tif.descriptions[0].startswith("elevation (m, positive up, re water level")
        assert tif.read(1, masked=True).max() < 0
    las = laspy.read(tmp_path / "run" / "soundings_after.laz")
    assert las.z[las.withheld == 0].max() < 0
    assert [a.direction for a in las.header.parse_crs().axis_info][-1] == "up"

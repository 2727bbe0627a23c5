"""Seaward site folders and tabular surveys: round trips and clear errors."""

from __future__ import annotations

import numpy as np
import pytest

from bathyslam.errors import SurveyFormatError
from bathyslam.io import detect_format, open_path
from bathyslam.io.seaward import read_seaward, write_seaward
from bathyslam.io.table import read_table, write_table
from bathyslam.survey import Survey


@pytest.fixture(scope="module")
def short(tiny_clean):
    """The first 40 pings of the clean shallow survey."""
    s = tiny_clean["shallow"].survey
    n = 40
    end = s.ping_offsets[n]
    return Survey(ping_time_s=s.ping_time_s[:n] + 1.6e9, soundings=s.soundings[:end],
                  ping_offsets=s.ping_offsets[:n + 1], meta={"name": "short"})


@pytest.fixture(scope="module")
def short_poses(tiny_clean):
    """The true poses of `short`'s pings: the navigation its files are written with."""
    return tiny_clean["shallow"].truth.poses[:40]


def test_seaward_round_trip(short, short_poses, tmp_path):
    folder = write_seaward(tmp_path / "site", short, short_poses)
    assert detect_format(folder) == "seaward"
    s = read_seaward(folder)
    assert np.allclose(s.ping_time_s, short.ping_time_s, atol=1e-6)
    assert np.array_equal(s.ping_offsets, short.ping_offsets)
    assert np.allclose(s.soundings, short.soundings, atol=1e-6)  # ASCII PCD precision
    assert np.allclose(s.provided_poses, short_poses, atol=1e-6)


def test_seaward_interpolates_and_drops_pings_outside_odometry(short, short_poses, tmp_path):
    folder = write_seaward(tmp_path / "site", short, short_poses)
    lines = (folder / "odom.csv").read_text().splitlines()
    # keep every other odometry row and drop the last five: pings get interpolated poses
    kept = [lines[0]] + lines[1:-5:2]
    (folder / "odom.csv").write_text("\n".join(kept) + "\n")
    s = read_seaward(folder)
    assert s.meta["dropped"]["outside_odometry"] == 5
    assert s.n_pings == 35
    err = np.linalg.norm(s.provided_poses[:, :3, 3] - short_poses[:35, :3, 3], axis=1)
    assert err.max() < 0.05  # linear interpolation over 0.4 s of boat motion


def test_pcd_reader_matches_open3d_and_checks_the_row_count(tmp_path):
    import open3d as o3d

    from bathyslam.io.pcd import read_pcd, write_pcd

    pts = np.random.default_rng(0).normal(size=(250, 3)) * 50
    for ascii_ in (True, False):  # files as open3d (and PCL) write them: float32
        path = tmp_path / f"o3d_{ascii_}.pcd"
        o3d.io.write_point_cloud(str(path),
                                 o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts)),
                                 write_ascii=ascii_)
        expected = np.asarray(o3d.io.read_point_cloud(str(path)).points)
        assert np.allclose(read_pcd(path), expected, atol=1e-5)
        raw = path.read_bytes()
        (tmp_path / "cut.pcd").write_bytes(raw[: len(raw) - 40])  # truncated
        with pytest.raises(SurveyFormatError, match="cut.pcd: header says 250 points"):
            read_pcd(tmp_path / "cut.pcd")
        (tmp_path / "more.pcd").write_bytes(raw.replace(b"POINTS 250", b"POINTS 100000"))
        with pytest.raises(SurveyFormatError, match="header says 100000 points"):
            read_pcd(tmp_path / "more.pcd")
    assert np.array_equal(read_pcd(write_pcd(tmp_path / "a.pcd", pts)), pts)  # ASCII is exact
    assert np.allclose(read_pcd(write_pcd(tmp_path / "b.pcd", pts, binary=True)), pts, atol=1e-5)
    for bad, why in ((b"", "empty file"), (b"hello\n", "no DATA line"),
                     (b"FIELDS x y\nSIZE 4 4\nTYPE F F\nPOINTS 0\nDATA ascii\n", "no 'z' field"),
                     (b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 1\nDATA ascii\n1 2 x\n",
                      "not a number"),
                     (b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 1\nDATA binary_compressed\n",
                      "not supported")):
        (tmp_path / "bad.pcd").write_bytes(bad)
        with pytest.raises(SurveyFormatError, match=why):
            read_pcd(tmp_path / "bad.pcd")


def test_seaward_errors(short, short_poses, tmp_path):
    folder = write_seaward(tmp_path / "site", short, short_poses)
    odom = (folder / "odom.csv").read_text().splitlines()
    shifted = [odom[0]] + [",".join([str(int(r.split(",")[0]) + 10**12)] + r.split(",")[1:2]
                                    + [str(int(r.split(",")[2]) + 10**12)] + r.split(",")[3:])
                           for r in odom[1:]]
    (folder / "odom.csv").write_text("\n".join(shifted) + "\n")
    with pytest.raises(SurveyFormatError, match="no ping lies within the odometry"):
        read_seaward(folder)
    (folder / "odom.csv").write_text("a,b\n1,2\n")
    with pytest.raises(SurveyFormatError, match="missing column"):
        read_seaward(folder)
    (folder / "odom.csv").write_text("\n".join([odom[0], odom[1], "1,2,x"]) + "\n")
    with pytest.raises(SurveyFormatError, match="line 3"):
        read_seaward(folder)
    with pytest.raises(SurveyFormatError, match="not a folder"):
        read_seaward(tmp_path / "nowhere")


@pytest.mark.parametrize("fmt", ["csv", "parquet"])
def test_table_round_trip(short, short_poses, tmp_path, fmt):
    folder = write_table(tmp_path / fmt, short, short_poses, fmt=fmt)
    assert detect_format(folder) == "table"
    s = read_table(folder)
    assert np.array_equal(s.ping_time_s, short.ping_time_s)
    assert np.array_equal(s.ping_offsets, short.ping_offsets)
    assert np.array_equal(s.soundings, short.soundings)
    assert np.allclose(s.provided_poses, short_poses, atol=1e-12)
    assert open_path(folder).n_soundings == short.n_soundings


def test_table_world_frame_and_time_keys(short, short_poses, tmp_path):
    folder = tmp_path / "world"
    write_table(folder, short, short_poses)
    world = short.world_soundings(short_poses)
    t = short.ping_time_s[short.ping_index()]
    np.savetxt(folder / "soundings.csv", np.column_stack([t, world]), delimiter=",",
               header="t_s,x_m,y_m,z_m", comments="", fmt="%.17g")
    s = read_table(folder, frame="world")
    assert np.allclose(s.soundings, short.soundings, atol=1e-9)


def test_table_errors(short, short_poses, tmp_path):
    folder = write_table(tmp_path / "t", short, short_poses)
    nav = (folder / "navigation.csv").read_text()
    (folder / "navigation.csv").write_text(nav.replace("heading_rad", "yaw"))
    with pytest.raises(SurveyFormatError, match="missing column.*heading_rad"):
        read_table(folder)
    lines = nav.splitlines()
    lines[3] = ",".join(["nan"] + lines[3].split(",")[1:])
    (folder / "navigation.csv").write_text("\n".join(lines) + "\n")
    with pytest.raises(SurveyFormatError, match="row 3: t_s is NaN"):
        read_table(folder)
    (folder / "navigation.csv").write_text(nav)
    (folder / "soundings.csv").write_text("ping,x_m,y_m,z_m\n999,1,2,3\n")
    with pytest.raises(SurveyFormatError, match="'ping' must index"):
        read_table(folder)
    (folder / "soundings.csv").unlink()
    with pytest.raises(SurveyFormatError, match="no soundings.csv"):
        read_table(folder)


def test_seaward_odometry_without_header_or_with_repeated_stamps_warns(short, short_poses, tmp_path,
                                                                      caplog):
    folder = write_seaward(tmp_path / "site", short, short_poses)
    lines = (folder / "odom.csv").read_text().splitlines()
    (folder / "odom.csv").write_text("\n".join(lines[1:]) + "\n")  # no header row
    s = read_seaward(folder)
    assert s.n_pings == short.n_pings and "no ROS column names" in caplog.text
    (folder / "odom.csv").write_text("\n".join([lines[0], *lines[1:], lines[-1]]) + "\n")
    assert read_seaward(folder).n_pings == short.n_pings
    assert "1 odometry rows repeat an earlier time stamp" in caplog.text

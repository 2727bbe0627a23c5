"""Absolute position fixes: the CSV file (`dataset.fixes`), their factors on the keyframes,
and a USBL outlier dropped."""

from __future__ import annotations

import numpy as np
import pytest

from bathyslam.absolute import keyframe_fixes
from bathyslam.config import GraphConfig
from bathyslam.errors import SurveyFormatError
from bathyslam.evaluation.trajectory import ate
from bathyslam.geometry import euler_to_matrix, make_poses
from bathyslam.graph import Edge, optimise
from bathyslam.io.fixes import read_fixes, write_fixes
from bathyslam.survey import FixData, Survey


def _survey(t0: float = 1000.0, n: int = 50, crs=None) -> Survey:
    meta = {"name": "s", "origin_m": [500000.0, 5600000.0], "crs": crs}
    return Survey(ping_time_s=t0 + np.arange(n, dtype=float), soundings=np.zeros((0, 3)),
                  ping_offsets=np.zeros(n + 1, dtype=np.int64), meta=meta)


def test_x_y_fixes_come_into_the_local_frame_and_those_outside_the_pings_are_counted(tmp_path):
    path = tmp_path / "fixes.csv"
    path.write_text("time,x,y,sigma_m,source\n1030.5,500010,5600020,2.5,usbl\n"
                    "1001,500001,5600002,1,gnss\n\n2000,0,0,1,late\n")
    fixes, dropped = read_fixes(path, _survey())
    assert dropped == 1
    assert fixes.t_s.tolist() == [1001.0, 1030.5]  # in time order
    assert fixes.xy_m.tolist() == [[1.0, 2.0], [10.0, 20.0]]
    assert fixes.sigma_m.tolist() == [1.0, 2.5]
    # written back in the survey's frame, read again: the same
    again, _ = read_fixes(write_fixes(tmp_path / "again.csv", fixes, (500000.0, 5600000.0)),
                          _survey())
    assert np.allclose(again.xy_m, fixes.xy_m) and np.allclose(again.t_s, fixes.t_s)


def test_lat_lon_fixes_are_projected_into_the_surveys_crs(tmp_path):
    from pyproj import Transformer

    lat, lon = 51.4, 3.1
    e, n = Transformer.from_crs("EPSG:4326", "EPSG:32631", always_xy=True).transform(lon, lat)
    path = tmp_path / "fixes.csv"
    path.write_text(f"lon,lat,time,sigma_m\n{lon},{lat},1010,3\n")
    survey = _survey(crs="EPSG:32631")
    fixes, _ = read_fixes(path, survey)
    assert fixes.xy_m[0] == pytest.approx([e - 500000.0, n - 5600000.0], abs=1e-3)
    with pytest.raises(SurveyFormatError, match="need the survey's CRS"):
        read_fixes(path, _survey())


@pytest.mark.parametrize("text, message", [
    (None, "fixes file not found"),
    ("time,x,sigma_m\n1,2,3\n", "needs time, either lat,lon or x,y"),
    ("x,y,sigma_m\n1,2,3\n", "no column 'time'"),
    ("time,x,y,sigma_m\n1010,2,x,3\n", "row 2: expected numbers"),
    ("time,x,y,sigma_m\n1010,2,3\n", "row 2: expected numbers"),
    ("time,x,y,sigma_m\n1010,2,nan,3\n", "row 2: NaN"),
    ("time,x,y,sigma_m\n1010,2,3,0\n", "row 2: sigma_m must be > 0"),
    ("time,lat,lon,sigma_m\n1010,95,3,1\n", "not on the Earth"),
    ("time,x,y,sigma_m\n", "no fixes after the header"),
    ("time,x,y,sigma_m\n5,1,1,1\n9,1,1,1\n", "none of its 2 fixes .* lies within"),
])
def test_a_bad_fixes_file_is_a_one_line_error(tmp_path, text, message):
    path = tmp_path / "fixes.csv"
    if text is not None:
        path.write_text(text)
    with pytest.raises(SurveyFormatError, match=message) as err:
        read_fixes(path, _survey(crs="EPSG:32631"))
    assert "\n" not in str(err.value) and str(path) in str(err.value)


def test_a_file_that_is_not_text_is_a_one_line_error(tmp_path):
    path = tmp_path / "fixes.csv"
    path.write_bytes(b"time,x,y,sigma_m\n\xff\xfe\x00")
    with pytest.raises(SurveyFormatError, match="not UTF-8"):
        read_fixes(path, _survey())


def _drifting_line(n: int = 81):
    """A straight line east, 5 m a keyframe; DR turns 0.2 deg a keyframe off it (a heading
    drift), the odometry says so with a matching sigma."""
    truth = make_poses(euler_to_matrix(np.zeros(n), np.zeros(n), np.zeros(n)),
                       np.column_stack([5.0 * np.arange(n), np.zeros(n), np.full(n, -30.0)]))
    yaw = np.radians(0.2) * np.arange(n)
    step = np.column_stack([5 * np.cos(yaw[:-1]), 5 * np.sin(yaw[:-1])])
    dr = make_poses(euler_to_matrix(np.zeros(n), np.zeros(n), yaw),
                    np.column_stack([np.vstack([[0, 0], np.cumsum(step, axis=0)]),
                                     np.full(n, -30.0)]))
    cov = np.diag([1e-6, 1e-6, np.radians(0.3) ** 2, 1e-4, 1e-4, 1e-4])
    odometry = [Edge(k - 1, k, np.linalg.solve(dr[k - 1], dr[k]), cov) for k in range(1, n)]
    return truth, dr, odometry


def test_fixes_at_the_ends_pull_the_track_to_them_and_a_usbl_outlier_is_dropped():
    truth, dr, odometry = _drifting_line()
    n = len(truth)
    t = np.arange(n, dtype=float) * 10.0  # keyframes 10 s apart, a ping each
    pings = np.arange(n)

    def fixes_at(times, offsets=None):
        xy = np.interp(times, t, truth[:, 0, 3])[:, None] * [1.0, 0.0]
        if offsets is not None:
            xy = xy + offsets
        data = FixData(t_s=np.asarray(times, float), xy_m=xy, sigma_m=np.full(len(times), 1.0))
        return keyframe_fixes(data, dr, t, pings, lambda a, b: np.full(len(a), 0.05))

    plain = optimise(dr, odometry, [], GraphConfig(heading_model="none"))
    ends = optimise(dr, odometry, [], GraphConfig(heading_model="none"),
                    fixes=fixes_at([0.0, 800.0]))
    assert ate(ends.poses, truth)["ate_rmse_m"] < 0.2 * ate(plain.poses, truth)["ate_rmse_m"]
    assert ends.fixes[1].before_m > 20 and ends.fixes[1].after_m < 1.0
    assert all(f.kept for f in ends.fixes)
    # USBL every 50 s, one of them 40 m off
    times = np.arange(0.0, 801.0, 50.0)
    offsets = np.zeros((len(times), 2))
    offsets[7] = [0.0, 40.0]
    usbl = optimise(dr, odometry, [], GraphConfig(heading_model="none"),
                    fixes=fixes_at(times, offsets))
    assert [f.kept for f in usbl.fixes] == [k != 7 for k in range(len(times))]
    assert usbl.fixes[7].after_m > 30
    assert ate(usbl.poses, truth)["ate_rmse_m"] < 0.5


def test_a_fix_between_keyframes_goes_to_the_nearest_with_the_dr_lever():
    truth, dr, _ = _drifting_line(5)
    t = np.array([0.0, 10.0, 20.0, 30.0, 40.0])
    pings = np.array([0, 2, 4])
    data = FixData(t_s=np.array([13.0]), xy_m=np.array([[60.0, 0.0]]), sigma_m=np.array([2.0]))
    (fix,) = keyframe_fixes(data, dr, t, pings, lambda a, b: np.full(len(a), 3.0 * np.sqrt(2)))
    assert fix.k == 1  # keyframe 1 is ping 2 at t = 20 s, the nearest
    at = 0.7 * dr[1, :3, 3] + 0.3 * dr[2, :3, 3]  # DR at 13 s
    assert dr[2, :3, :3] @ fix.lever_m + dr[2, :3, 3] == pytest.approx(at)
    assert fix.sigma_m == pytest.approx(np.hypot(2.0, 3.0))

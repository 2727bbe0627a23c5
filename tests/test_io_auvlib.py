"""auvlib .cereal: exact round trip, vehicle-frame conversion, every kind of bad file."""

from __future__ import annotations

import struct
import time

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bathyslam.errors import SurveyFormatError
from bathyslam.geometry import make_poses, euler_to_matrix, matrix_to_euler
from bathyslam.io import open_path
from bathyslam.io.auvlib import read_auvlib, write_auvlib, write_survey_auvlib


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    """Six pings (one empty) with known world-frame beams, written with the writer."""
    rng = np.random.default_rng(0)
    n = 6
    t = 1.5e9 + np.arange(n) * 0.5
    poses = make_poses(euler_to_matrix(rng.normal(0, 0.05, n), rng.normal(0, 0.05, n),
                                       rng.uniform(-3, 3, n)), rng.normal(0, 50, (n, 3)))
    counts = np.array([5, 0, 7, 3, 4, 6])
    offsets = np.concatenate([[0], np.cumsum(counts)])
    world = rng.normal(0, 30, (offsets[-1], 3))
    path = write_auvlib(tmp_path_factory.mktemp("cereal") / "small.cereal", t, poses, world,
                        offsets)
    return path, t, poses, world, offsets


def test_round_trip(small):
    path, t, poses, world, offsets = small
    s = read_auvlib(path)
    assert np.array_equal(s.ping_time_s, t)
    assert np.array_equal(s.ping_offsets, offsets)  # the empty ping is kept
    assert s.beams_per_ping()[1] == 0
    roll, pitch, yaw = matrix_to_euler(poses[:, :3, :3])
    assert np.allclose(s.provided_poses, make_poses(euler_to_matrix(roll, pitch, yaw),
                                                    poses[:, :3, 3]), atol=1e-15)
    assert np.allclose(s.world_soundings(s.provided_poses), world, atol=1e-9)
    # soundings are in each ping's vehicle frame
    k = 2
    R, p = poses[k, :3, :3], poses[k, :3, 3]
    assert np.allclose(s.ping_soundings(k), (world[offsets[k]:offsets[k + 1]] - p) @ R,
                       atol=1e-9)
    # writing what was read gives the same file
    again = write_auvlib(path.with_name("again.cereal"), s.ping_time_s, s.provided_poses,
                         s.world_soundings(s.provided_poses), s.ping_offsets)
    assert read_auvlib(again).ping_time_s.tolist() == t.tolist()


def test_simulated_survey_round_trip(tiny_deep, tmp_path):
    s = tiny_deep.survey
    path = write_survey_auvlib(s, tmp_path / "sim.cereal", tiny_deep.truth.poses)
    back = open_path(path)
    assert np.array_equal(back.ping_offsets, s.ping_offsets)
    assert np.allclose(back.soundings, s.soundings, atol=1e-9)
    assert np.allclose(back.provided_poses, tiny_deep.truth.poses, atol=1e-12)


def _corrupt(path, data, tmp_path, name):
    out = tmp_path / name
    out.write_bytes(data)
    return out


def test_missing_empty_and_truncated(small, tmp_path):
    path = small[0]
    data = path.read_bytes()
    with pytest.raises(SurveyFormatError, match="file not found"):
        read_auvlib(tmp_path / "none.cereal")
    with pytest.raises(SurveyFormatError, match="empty file"):
        read_auvlib(_corrupt(path, b"", tmp_path, "empty.cereal"))
    for cut in (4, 8, 20, len(data) // 2, len(data) - 1):
        with pytest.raises(SurveyFormatError, match=r"truncated\.cereal: .*byte offset \d+"):
            read_auvlib(_corrupt(path, data[:cut], tmp_path, "truncated.cereal"))


def test_counts_past_the_end_or_absurd(small, tmp_path):
    path = small[0]
    data = bytearray(path.read_bytes())
    huge = bytearray(data)
    huge[:8] = struct.pack("<Q", 10**15)
    with pytest.raises(SurveyFormatError, match="ping count .* cannot fit"):
        read_auvlib(_corrupt(path, bytes(huge), tmp_path, "huge.cereal"))
    # first ping's beam count: 8 bytes after id(4) + len(8) + string + 81-byte header - 8
    n_str = struct.unpack_from("<Q", data, 12)[0]
    m_at = 8 + 12 + n_str + 81 - 8
    bad = bytearray(data)
    bad[m_at:m_at + 8] = struct.pack("<Q", 10**9)
    with pytest.raises(SurveyFormatError, match=r"ping 0, byte offset \d+: beam count"):
        read_auvlib(_corrupt(path, bytes(bad), tmp_path, "beams.cereal"))
    bad = bytearray(data)
    bad[m_at:m_at + 8] = struct.pack("<Q", 5000)
    with pytest.raises(SurveyFormatError, match="ping 0.*truncated"):
        read_auvlib(_corrupt(path, bytes(bad), tmp_path, "beams2.cereal"))


def test_a_beam_that_is_not_3x1_is_named_by_ping_and_offset(small, tmp_path):
    path, _, _, world, offsets = small
    data = bytearray(path.read_bytes())
    beam = offsets[2] + 3  # ping 2's fourth beam
    at = bytes(data).find(struct.pack("<ii3d", 3, 1, *world[beam]))
    assert at > 0
    data[at:at + 4] = struct.pack("<i", 2)
    with pytest.raises(SurveyFormatError, match=rf"ping 2, byte offset {at}: beam is not a 3x1"):
        read_auvlib(_corrupt(path, bytes(data), tmp_path, "shape.cereal"))


def test_non_finite_values(small, tmp_path):
    path, t, poses, world, offsets = small
    w = world.copy()
    w[3] = np.nan
    w[9, 1] = np.inf
    p = write_auvlib(tmp_path / "nan_beams.cereal", t, poses, w, offsets)
    s = read_auvlib(p)
    assert s.n_soundings == len(world) - 2 and s.meta["dropped"]["non_finite_soundings"] == 2
    assert np.all(np.isfinite(s.soundings))
    bad_poses = poses.copy()
    bad_poses[4, 0, 3] = np.nan
    p = write_auvlib(tmp_path / "nan_pose.cereal", t, bad_poses, world, offsets)
    with pytest.raises(SurveyFormatError, match="ping 4.*pose .* NaN"):
        read_auvlib(p)


def test_unordered_and_duplicated_time_stamps(small, tmp_path, caplog):
    path, t, poses, world, offsets = small
    order = np.array([0, 2, 1, 3, 4, 5])
    counts = np.diff(offsets)[order]
    w = np.concatenate([world[offsets[k]:offsets[k + 1]] for k in order])
    p = write_auvlib(tmp_path / "unordered.cereal", t[order], poses[order], w,
                     np.concatenate([[0], np.cumsum(counts)]))
    with caplog.at_level("WARNING"):
        s = read_auvlib(p)
    assert "not in order" in caplog.text
    assert np.array_equal(s.ping_time_s, t) and np.array_equal(s.ping_offsets, offsets)
    t_dup = t.copy()
    t_dup[3] = t_dup[2]
    p = write_auvlib(tmp_path / "dup.cereal", t_dup, poses, world, offsets)
    with pytest.raises(SurveyFormatError, match="share the time stamp .* but differ"):
        read_auvlib(p)


@settings(max_examples=60, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_random_damage_parses_or_raises_our_error(small, tmp_path, data):
    raw = bytearray(small[0].read_bytes())
    if data.draw(st.booleans()):
        raw = raw[:data.draw(st.integers(0, len(raw)))]
    for _ in range(data.draw(st.integers(0, 4))):
        if raw:
            i = data.draw(st.integers(0, len(raw) - 1))
            raw[i] = data.draw(st.integers(0, 255))
    path = tmp_path / "fuzz.cereal"
    path.write_bytes(bytes(raw))
    start = time.perf_counter()
    try:
        s = read_auvlib(path)
    except SurveyFormatError:
        pass
    else:
        assert np.all(np.isfinite(s.soundings)) and np.all(np.diff(s.ping_time_s) > 0)
    assert time.perf_counter() - start < 2.0

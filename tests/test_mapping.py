"""The corrected map: per-ping interpolation of keyframe corrections, survey lines,
consistency error (against a brute-force version) and the map outputs."""

from __future__ import annotations

import numpy as np
import pytest

from bathyslam.config import MappingConfig
from bathyslam.geometry import euler_to_matrix, make_poses, se3_exp, travelled
from bathyslam.io.ply import write_ply
from bathyslam.mapping import (consistency, correct_poses, depth_grid, map_grids, plot_maps,
                               survey_lines)


def track(n=300):
    yaw = np.linspace(0, 1.0, n)
    xy = np.column_stack([np.cumsum(np.cos(yaw)), np.cumsum(np.sin(yaw))])
    return make_poses(euler_to_matrix(0 * yaw, 0 * yaw, yaw), np.column_stack([xy, -np.ones(n)]))


def test_correct_poses_is_exact_at_keyframes_and_continuous():
    dr = track()
    dist = travelled(dr[:, :3, 3])
    kf = np.array([0, 60, 150, 299])
    rng = np.random.default_rng(0)
    opt = dr[kf] @ se3_exp(rng.normal(0, [0.01] * 3 + [0.5] * 3, (4, 6)))
    out = correct_poses(dr, dist, kf, opt)
    assert np.allclose(out[kf], opt, atol=1e-9)
    steps = np.linalg.norm(np.diff(out[:, :3, 3], axis=0), axis=1)
    assert steps.max() < 1.1  # dr steps are 1 m; corrections add a little
    assert np.allclose(correct_poses(dr, dist, kf, dr[kf]), dr, atol=1e-9)


def test_a_pure_shift_is_interpolated_linearly_in_distance():
    dr = track()
    dist = travelled(dr[:, :3, 3])
    kf = np.array([0, 200])
    opt = dr[kf].copy()
    opt[1, :3, 3] += [4.0, -2.0, 0.0]
    out = correct_poses(dr, dist, kf, opt)
    frac = dist[100] / dist[200]
    assert np.allclose(out[100, :3, 3] - dr[100, :3, 3], frac * np.array([4.0, -2.0, 0.0]),
                       atol=1e-6)
    assert np.allclose(out[250, :3, 3] - dr[250, :3, 3], [4.0, -2.0, 0.0],
                       atol=1e-6)  # after the last


def lawnmower(legs=4, length=200, spacing=30):
    poses = []
    for k in range(legs):
        y = k * spacing
        xs = np.arange(0, length, 1.0)
        yaw = 0.0 if k % 2 == 0 else np.pi
        xs = xs if k % 2 == 0 else xs[::-1]
        for x in xs:
            poses.append(make_poses(euler_to_matrix(0.0, 0.0, yaw), np.array([x, y, -50.0])))
        if k < legs - 1:  # a half-circle turn
            for a in np.linspace(0, np.pi, 40)[1:-1]:
                cx = length if k % 2 == 0 else 0.0
                sgn = 1 if k % 2 == 0 else -1
                p = np.array([cx + sgn * spacing / 2 * np.sin(a), y + spacing / 2 * (1 - np.cos(a)),
                              -50.0])
                poses.append(make_poses(euler_to_matrix(0.0, 0.0, yaw + a * sgn), p))
    return np.array(poses)


def test_survey_lines_split_a_lawnmower_at_its_turns():
    poses = lawnmower()
    line = survey_lines(poses, travelled(poses[:, :3, 3]), MappingConfig(), 50.0)
    assert line.max() + 1 == 4
    assert np.all(line[:150] == 0)


def brute_consistency(world, line, cell):
    origin = world[:, :2].min(axis=0)
    ij = np.floor((world[:, :2] - origin) / cell).astype(int)
    spreads = []
    for c in {tuple(x) for x in ij}:
        in_cell = np.all(ij == c, axis=1) & (line >= 0)
        means = [world[in_cell & (line == n), 2].mean() for n in np.unique(line[in_cell])]
        if len(means) >= 2:
            spreads.append(np.std(means))
    return np.mean(spreads), len(spreads)


@pytest.mark.parametrize("dense", [4, 0])
def test_consistency_matches_brute_force(dense, monkeypatch):
    """Keys counted densely (the default, where there are few) and sorted (where there are
    many: forced with DENSE_KEYS = 0) give the brute force's numbers, and each other's."""
    import bathyslam.mapping as mapping

    monkeypatch.setattr(mapping, "DENSE_KEYS", dense)
    rng = np.random.default_rng(2)
    world = np.column_stack([rng.uniform(0, 10, 400), rng.uniform(0, 6, 400),
                             rng.normal(0, 1, 400)])
    ping_line = rng.integers(-1, 4, 40)
    offsets = np.arange(0, 401, 10)
    c = consistency(world, ping_line, offsets, 2.0)
    mean, cells = brute_consistency(world, np.repeat(ping_line, 10), 2.0)
    assert c.metrics()["consistency_mean_m"] == pytest.approx(mean, rel=1e-12)
    assert c.metrics()["cells_multi_line"] == cells
    monkeypatch.setattr(mapping, "DENSE_KEYS", 4 - dense)
    other = consistency(world, ping_line, offsets, 2.0)
    assert np.array_equal(other.cells, c.cells) and np.array_equal(other.spread, c.spread)


@pytest.mark.parametrize("inside", [True, False])
def test_depth_grid_matches_brute_force(inside):
    """Mean depth per cell against a loop over soundings, with every sounding on the grid (the
    fast path) and with some off it."""
    rng = np.random.default_rng(7)
    pts = rng.uniform(0, 20, (300, 3))
    origin, shape = (np.zeros(2), (5, 4)) if inside else (np.array([3.0, -2.0]), (3, 6))
    grid = depth_grid(pts, origin, shape, 5.0)
    sums, counts = {}, {}
    for x, y, z in pts:
        c = (int(np.floor((x - origin[0]) / 5.0)), int(np.floor((y - origin[1]) / 5.0)))
        if 0 <= c[0] < shape[0] and 0 <= c[1] < shape[1]:
            sums[c], counts[c] = sums.get(c, 0.0) + z, counts.get(c, 0) + 1
    assert np.isnan(grid).sum() == shape[0] * shape[1] - len(sums)
    for c, total in sums.items():
        assert grid[c] == pytest.approx(total / counts[c], rel=1e-12)


def test_consistency_sees_a_vertical_offset_between_lines(tmp_path):
    rng = np.random.default_rng(3)
    xy = rng.uniform(0, 20, (2000, 2))
    z = np.sin(xy[:, 0] / 3)
    a = np.column_stack([xy, z])
    b = np.column_stack([xy, z + 0.4])
    offsets = np.array([0, 2000, 4000])
    good = consistency(np.vstack([a, a]), np.array([0, 1]), offsets, 1.0).metrics()
    bad = consistency(np.vstack([a, b]), np.array([0, 1]), offsets, 1.0)
    assert good["consistency_mean_m"] < 1e-9
    assert bad.metrics()["consistency_mean_m"] == pytest.approx(0.2, abs=1e-9)
    fine = consistency(np.vstack([a, a]), np.array([0, 1]), offsets, 1.0)
    grids = map_grids(np.vstack([a, b]), np.vstack([a, a]), bad, fine)
    assert np.nanmax(grids.spread_before) == pytest.approx(0.2)
    assert np.nanmax(grids.spread_after) < 1e-9
    png = plot_maps(grids, bad, fine, tmp_path / "maps.png", title="test")
    assert png.stat().st_size > 10_000
    import open3d as o3d

    ply = write_ply(tmp_path / "map.ply", a, ping=np.arange(len(a), dtype=np.uint32))
    assert np.array_equal(np.asarray(o3d.io.read_point_cloud(str(ply)).points), a)  # interop


def test_ply_on_a_full_disk_raises_and_keeps_the_earlier_file(tmp_path):
    """Under RLIMIT_FSIZE the write fails with OSError and the earlier PLY stays whole."""
    import subprocess
    import sys

    good = write_ply(tmp_path / "map.ply", np.ones((10, 3)))
    before = good.read_bytes()
    code = ("import resource, numpy as np; from bathyslam.io.ply import write_ply\n"
            "resource.setrlimit(resource.RLIMIT_FSIZE, (100_000, 100_000))\n"
            f"write_ply({str(good)!r}, np.zeros((100_000, 3)))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode != 0 and "OSError" in out.stderr  # EFBIG: File too large
    assert good.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["map.ply"]  # no temporary left

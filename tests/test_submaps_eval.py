"""Keyframes/submaps and the loop evaluation (PR, AP, balanced protocol)."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bathyslam.config import SubmapConfig
from bathyslam.evaluation.loops import average_precision, balanced_pairs, evaluate, pair_labels
from bathyslam.geometry import extent
from bathyslam.submaps import (build_keyframes, crop, full_crop, keyframe_pings, ping_boxes,
                               lexicographic_order, ping_window, unique_rows)

ROOT = Path(__file__).resolve().parents[1]


def test_keyframe_pings_follow_travelled_distance():
    distance = np.cumsum(np.r_[0, np.full(99, 2.0)])  # 2 m per ping
    assert keyframe_pings(distance, 10.0).tolist() == list(range(0, 100, 5))


def test_crops_square_cylinder_vehicle_and_duplicates():
    rng = np.random.default_rng(0)
    pts = np.column_stack([rng.uniform(-20, 20, (4000, 2)), rng.normal(0, 1, 4000)])
    pts = np.vstack([pts, pts[:10]])  # duplicates
    pose = np.eye(4)
    sq = crop(pts, pose, SubmapConfig(keyframe_spacing_m=1, crop_half_size_m=10))
    assert np.all(np.abs(sq[:, :2]) <= 10) and len(sq) == len(unique_rows(sq))
    cyl = crop(pts, pose, SubmapConfig(keyframe_spacing_m=1, crop_half_size_m=10, crop="cylinder"))
    assert np.all(np.hypot(cyl[:, 0], cyl[:, 1]) <= 10) and len(cyl) < len(sq)
    c, s = np.cos(0.5), np.sin(0.5)
    pose[:2, :2] = [[c, -s], [s, c]]
    veh = crop(pts, pose,
               SubmapConfig(keyframe_spacing_m=1, crop_half_size_m=10, crop_frame="vehicle"))
    local = veh[:, :2] @ pose[:2, :2]
    assert np.all(np.abs(local) <= 10 + 1e-9)
    assert not np.all(np.abs(veh[:, :2]) <= 10)


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 60), st.integers(1, 5), st.integers(0, 2**32 - 1))
def test_lexicographic_order_and_unique_rows_match_lexsort(n, levels, seed):
    rng = np.random.default_rng(seed)
    p = rng.integers(0, levels, (n, 3)) * 0.5  # few values: ties and exact duplicates
    p[rng.random(n) < 0.3, 0] = -0.0  # -0.0 and 0.0 tie too
    p[:, 1:] += rng.random((n, 2)) < 0.2
    expect = np.lexsort((p[:, 2], p[:, 1], p[:, 0]))
    assert np.array_equal(lexicographic_order(p), expect)
    rows = sorted({tuple(r) for r in p.tolist()})
    assert np.array_equal(unique_rows(p), np.array(rows).reshape(-1, 3))


def test_build_keyframes_is_seeded_and_skips_thin_crops(tiny_deep):
    s = tiny_deep.survey
    poses = tiny_deep.truth.poses
    dist = np.r_[0, np.cumsum(np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1))]
    cfg = SubmapConfig(keyframe_spacing_m=100, crop_half_size_m=100, n_points=2048)
    a, skipped = build_keyframes(s, poses, dist, cfg, seed=1)
    b, _ = build_keyframes(s, poses, dist, cfg, seed=1, threads=3)  # the same on any threads
    c, _ = build_keyframes(s, poses, dist, cfg, seed=2)
    assert len(a) > 5 and skipped == 0 and len(b) == len(a)
    assert all(np.array_equal(x.points, y.points) and np.array_equal(x.crop_rows, y.crop_rows)
               and (x.id, x.ping) == (y.id, y.ping) for x, y in zip(a, b))
    assert not np.array_equal(a[3].points, c[3].points)
    assert all(len(k.points) == 2048 and k.n_cropped > 2048 for k in a)
    strict = SubmapConfig(keyframe_spacing_m=100, crop_half_size_m=100, min_points=10**7)
    assert build_keyframes(s, poses, dist, strict, seed=1) == ([], len(a))


def test_world_soundings_place_each_ping_by_its_pose(tiny_deep):
    """Each ping placed by its R p + t (to 1e-9 m); the same bits on any threads and block."""
    s = tiny_deep.survey
    poses = tiny_deep.truth.poses
    o = s.ping_offsets
    slow = np.concatenate([s.soundings[o[k]:o[k + 1]] @ poses[k, :3, :3].T + poses[k, :3, 3]
                           for k in range(s.n_pings)])
    assert np.allclose(s.world_soundings(poses), slow, rtol=0, atol=1e-9)
    assert np.array_equal(s.world_soundings(poses, 7, threads=3), s.world_soundings(poses))


def test_world_extent_is_the_box_of_the_world_soundings(tiny_deep):
    """Block by block, on threads, with empty pings among them: the same box as the whole
    georeferenced array's."""
    s = tiny_deep.survey
    keep = np.ones(s.n_soundings, dtype=bool)
    keep[s.ping_offsets[7]:s.ping_offsets[14]] = False  # pings 7-13: a block of 7 without any
    counts = np.diff(s.ping_offsets)
    counts[7:14] = 0
    holed = replace(s, soundings=s.soundings[keep],
                    ping_offsets=np.r_[0, np.cumsum(counts)].astype(np.int64))
    poses = tiny_deep.truth.poses
    box = extent(holed.world_soundings(poses))
    assert np.array_equal(holed.world_extent(poses), box)
    assert np.array_equal(holed.world_extent(poses, 7, threads=3), box)


def test_submaps_stop_at_the_navigation_jumps(tiny_deep):
    assert ping_window(50, 10, 100) == (40, 61)
    assert ping_window(50, 10, 100, np.array([44, 55, 80])) == (45, 56)  # jumps 44|45, 55|56
    assert ping_window(45, 10, 100, np.array([44])) == (45, 56)
    assert ping_window(44, 10, 100, np.array([44])) == (34, 45)
    assert ping_window(5, 10, 8, np.array([2])) == (3, 8)
    s = tiny_deep.survey
    poses = tiny_deep.truth.poses
    cfg = SubmapConfig(keyframe_spacing_m=100, crop_half_size_m=100, half_window_pings=60)
    world = s.world_soundings(poses)
    k = 200
    whole = full_crop(world, s.ping_offsets, k, poses[k], cfg)
    cut = full_crop(world, s.ping_offsets, k, poses[k], cfg, breaks=np.array([180, 230]))
    own = crop(world[s.ping_offsets[181]:s.ping_offsets[231]], poses[k], cfg)
    assert len(cut) < len(whole) and np.array_equal(cut, own)
    dist = np.r_[0, np.cumsum(np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1))]
    kfs, _ = build_keyframes(s, poses, dist, cfg, seed=1, world=world, breaks=np.array([180, 230]))
    near = next(kf for kf in kfs if 181 <= kf.ping <= 230)
    assert near.n_cropped == len(full_crop(world, s.ping_offsets, near.ping, near.pose, cfg,
                                           breaks=np.array([180, 230])))
    assert near.n_cropped < len(full_crop(world, s.ping_offsets, near.ping, near.pose, cfg))
    # its crop rows gather the full crop: brute force, the distinct soundings of its pings
    # inside the square, in lexicographic order
    lo, hi = ping_window(near.ping, 60, len(s.ping_offsets) - 1, np.array([180, 230]))
    window = world[s.ping_offsets[lo]:s.ping_offsets[hi]]
    inside = np.all(np.abs(window[:, :2] - near.pose[:2, 3]) <= 100, axis=1)
    assert np.array_equal(world[near.crop_rows], np.unique(window[inside], axis=0))
    assert near.crop_rows.dtype == np.int32


@pytest.mark.parametrize("shape, frame", [("square", "world"), ("square", "vehicle"),
                                          ("cylinder", "world")])
def test_crops_from_the_pings_boxes_are_the_whole_windows_crops(tiny_deep, shape, frame):
    """Looking only at the pings whose box meets the crop gives the crop of the whole window,
    with empty pings and pings that leave and re-enter the crop among them."""
    s = tiny_deep.survey
    poses, offsets = tiny_deep.truth.poses, s.ping_offsets.copy()
    world = s.world_soundings(poses)
    counts = np.diff(offsets)
    counts[100:110] = 0  # ten empty pings: their soundings dropped
    keep = np.repeat(np.diff(offsets) == counts, np.diff(offsets))
    world, offsets = world[keep], np.r_[0, np.cumsum(counts)]
    cfg = SubmapConfig(keyframe_spacing_m=50, crop_half_size_m=60, half_window_pings=150,
                       crop=shape,
                       crop_frame=frame)
    boxes = ping_boxes(world, offsets)
    assert np.isinf(boxes[100:110]).all()
    for k in range(0, len(counts), 37):
        plain = full_crop(world, offsets, k, poses[k], cfg)
        assert np.array_equal(full_crop(world, offsets, k, poses[k], cfg, boxes=boxes), plain)


def test_average_precision_matches_brute_force():
    rng = np.random.default_rng(4)
    scores = rng.normal(size=300).round(1)  # ties included
    labels = (rng.random(300) < 0.4).astype(int)
    order = np.argsort(-scores)
    # brute force: precision at each distinct threshold, weighted by the recall step
    ap, prev_r = 0.0, 0.0
    for t in sorted(set(scores), reverse=True):
        pred = scores >= t
        tp = (pred & (labels == 1)).sum()
        p, r = tp / pred.sum(), tp / labels.sum()
        ap += (r - prev_r) * p
        prev_r = r
    assert average_precision(scores, labels) == pytest.approx(ap)
    assert average_precision(np.r_[2.0, 1.0], np.r_[1, 0]) == 1.0
    del order


def test_labels_protocol_and_evaluate():
    assert pair_labels(np.array([10, 49, 50, 200, 201]), 100.0).tolist() == [1, 1, -1, -1, 0]
    xy = np.column_stack([np.r_[np.arange(50) * 10.0, np.arange(50) * 10.0],
                          np.r_[np.zeros(50), np.full(50, 5.0)]])
    pings = np.arange(100) * 100
    pairs, labels = balanced_pairs(xy, pings, 20.0, 1000, np.random.default_rng(0))
    assert (labels == 1).sum() == (labels == 0).sum() > 10
    d = np.linalg.norm(xy[pairs[:, 0]] - xy[pairs[:, 1]], axis=1)
    assert np.all(d[labels == 1] < 10) and np.all(d[labels == 0] > 40)
    assert np.all(pings[pairs[:, 1]] - pings[pairs[:, 0]] >= 1000)
    e = evaluate(np.r_[3.0, 2.0, 1.0, 0.5], np.r_[1, 0, 1, 0], 1.5)
    assert e["precision_at_threshold"] == 0.5 and e["recall_at_threshold"] == 0.5


def test_loops_command_writes_csv_plot_and_ap(tmp_path):
    # a small survey and fewer points, so it runs in seconds
    out = subprocess.run(
        [sys.executable, "-m", "bathyslam", "loops", str(ROOT / "configs/synthetic.yaml"),
         "-o", str(tmp_path / "run"),
         "--set", "simulation.trajectory.n_lines=3", "--set",
         "simulation.trajectory.line_length_m=400",
         "--set", "simulation.trajectory.cross_line_headings_deg=[90]",
         "--set", "simulation.terrain.margin_m=120", "--set", "submaps.n_points=1024",
         "--set", "submaps.min_points=256", "--set", "pcss.neighbours=20",
         "--set", "pcss.exclude_recent_pings=300", "--set", "submaps.half_window_pings=100",
         "--set", "compute.workers=1"],
        capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    run = tmp_path / "run"
    rows = (run / "loops.csv").read_text().splitlines()
    assert rows[0].startswith("query_kf,match_kf,query_ping,match_ping,gamma,G_mu")
    assert len(rows) > 10
    assert (run / "pr_curve.png").stat().st_size > 1000
    report = json.loads((run / "report.json").read_text())
    assert report["stages"]["detection"]["pairs_scored"] == len(rows) - 1
    assert 0.0 <= report["evaluation"]["paper_protocol"]["ap"] <= 1.0
    assert list((run / "cache" / "features").glob("*.npz"))


def test_pairs_that_could_not_be_scored_rank_last():
    from bathyslam.evaluation.loops import evaluate

    labels = np.array([1, 0, 1, 0, 0, 1, 0, 0])
    none = evaluate(np.full(8, np.nan), labels, 2.95)  # was AP 1.0 and best F1 1.0
    assert none["ap"] == pytest.approx(3 / 8) and none["best_f1"] < 1.0
    some = np.where(labels == 1, 5.0, np.nan)
    assert evaluate(some, labels, 2.95)["ap"] == 1.0


def test_report_json_stays_json_with_infinities(tmp_path):
    import json

    from bathyslam.outputs import write_json

    path = write_json(tmp_path / "r.json", {"a": float("inf"), "b": [float("-inf"), 1.5]})
    assert json.loads(path.read_text()) == {"a": None, "b": [None, 1.5]}
    assert "Infinity" not in path.read_text()

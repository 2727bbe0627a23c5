"""Baselines against brute force / known cases, and `benchmark --quick` end to end."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import yaml

from bathyslam.evaluation.baselines.keypoints import depth_image
from bathyslam.evaluation.baselines.scan_context import (N_RINGS, N_SECTORS, scan_context,
                                                          scan_context_distance)

ROOT = Path(__file__).resolve().parents[1]


def test_scan_context_bins_match_a_loop():
    rng = np.random.default_rng(0)
    pts = np.column_stack([rng.uniform(-10, 10, (500, 2)), rng.normal(0, 1, 500)])
    sc = scan_context(pts, np.zeros(3), 10.0)
    ref = np.zeros((N_RINGS, N_SECTORS))
    zmin = pts[:, 2].min()
    for x, y, z in pts:
        r = np.hypot(x, y)
        if r >= 10.0:
            continue
        ring = min(int(r / 10.0 * N_RINGS), N_RINGS - 1)
        sector = min(int((np.arctan2(y, x) + np.pi) / (2 * np.pi) * N_SECTORS), N_SECTORS - 1)
        ref[ring, sector] = max(ref[ring, sector], z - zmin)
    assert np.allclose(sc, ref)


def test_scan_context_distance_is_rotation_invariant():
    rng = np.random.default_rng(1)
    pts = np.column_stack([rng.uniform(-10, 10, (4000, 2)), rng.normal(0, 1, 4000)])
    a = scan_context(pts, np.zeros(3), 10.0)
    turn = 2 * np.pi * 7 / N_SECTORS  # a whole number of sectors
    c, s = np.cos(turn), np.sin(turn)
    rotated = pts @ np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]])
    b = scan_context(rotated, np.zeros(3), 10.0)
    other = scan_context(np.column_stack([pts[:, :2], rng.normal(0, 1, 4000)]), np.zeros(3), 10.0)
    assert scan_context_distance(a, b) < 0.02 < scan_context_distance(a, other)


def test_depth_image_is_uint8_and_spans_the_range():
    rng = np.random.default_rng(2)
    xy = rng.uniform(-10, 10, (20000, 2))
    pts = np.column_stack([xy, np.sin(xy[:, 0])])
    img = depth_image(pts, np.zeros(3), 10.0)
    assert img.dtype == np.uint8 and img.shape == (64, 64) and img.max() == 255 and img.min() == 0


def test_benchmark_quick_writes_the_report(tmp_path):
    cfg = {"seed": 7,
           "simulation": {"preset": "deep", "sensors": {"quality": "poor"},
                          "trajectory": {"n_lines": 3, "line_length_m": 500.0,
                                         "cross_line_headings_deg": [90.0]},
                          "terrain": {"margin_m": 150.0}},
           "submaps": {"keyframe_spacing_m": 25.0, "crop_half_size_m": 100.0, "n_points": 2048,
                       "min_points": 512, "half_window_pings": 100},
           "pcss": {"neighbours": 30, "exclude_recent_pings": 300}}
    path = tmp_path / "small.yaml"
    path.write_text(yaml.safe_dump(cfg))
    out = subprocess.run([sys.executable, "-m", "bathyslam", "benchmark", str(path), "-o",
                          str(tmp_path / "bench"), "--quick"], capture_output=True, text=True,
                         cwd=ROOT)
    assert out.returncode == 0, out.stderr
    report = json.loads((tmp_path / "bench" / "benchmark.json").read_text())
    methods = report["surveys"]["small"]["methods"]
    for name in ("Scan Context", "SIFT keypoints (Hammond 2015)", "PCSS crop cylinder",
                 "PCSS means only", "PCSS pairing all_pairs", "PCSS curvature quadric"):
        assert 0.0 <= methods[name]["ap"] <= 1.0, name
    assert "ap" in methods["MapClosures"] or "not_installed" in methods["MapClosures"]
    place = methods["place (position-free NCC)"]
    assert 0.0 <= place["ap"] <= 1.0 and 0.0 <= place["ap_position_free"] <= 1.0
    slam = report["surveys"]["small"]["slam"]
    assert slam["PCSS"]["ate_rmse_m"] < slam["PCSS"]["dr_ate_rmse_m"]
    md = (tmp_path / "bench" / "benchmark.md").read_text()
    assert "## Average precision" in md and "## SLAM" in md
    assert (tmp_path / "bench" / "pr_small.png").stat().st_size > 10_000

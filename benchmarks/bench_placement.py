"""Placement of vendor soundings on the projected grid: plan error per real file against an
independent geodesic placement (tests/test_placement.py), with the grid convergence and
scale (as read) and without them (as before), and the cost of the two exact ways to place a
survey: PROJ's factors once per ping, or a geodesic and a projection per sounding. Then the
grid each file gets: the old cell (0.05 d of the shipped vendor configs) against the auto
one (scales.py), with the soundings' median nearest-neighbour spacing and the share of the
cells inside the soundings' hull that hold one.

    .venv/bin/python benchmarks/bench_placement.py [--repeat 5]

Writes benchmarks/results/placement.md.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from results_table import median_time, save_table

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from real_files import FILES, REAL  # noqa: E402
from test_placement import geodesic_placement  # noqa: E402

import bathyslam.io.swath as swath  # noqa: E402
from bathyslam.crs import Georef  # noqa: E402
from bathyslam.io import open_path  # noqa: E402
from bathyslam.io import gsf, kmall, kongsberg_all, xtf  # noqa: E402

READERS = (gsf, kongsberg_all, kmall, xtf)


def plan_errors(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Plan error (m) of every sounding against the geodesic: with the grid factors, without."""
    seen, real = [], swath.swaths_to_survey

    def capture(sw, **kwargs):
        seen.append(sw)
        return real(sw, **kwargs)

    out = []
    factors = Georef.grid_factors
    for use in (True, False):
        for module in READERS:
            module.swaths_to_survey = capture
        if not use:
            Georef.grid_factors = lambda self, x, y: (np.zeros(len(x)), np.ones(len(x)))
        try:
            survey = open_path(path)
        finally:
            Georef.grid_factors = factors
            for module in READERS:
                module.swaths_to_survey = real
        world = survey.world_soundings(survey.provided_poses)
        e, n, _ = geodesic_placement(seen[-1], survey.meta["crs"])
        e0, n0 = survey.meta["origin_m"]
        out.append(np.hypot(world[:, 0] + e0 - e, world[:, 1] + n0 - n))
    return out[0], out[1]


def cost(repeat: int, pings: int = 4000, beams: int = 400) -> tuple[float, float]:
    """Seconds to place `pings` x `beams` soundings: factors per ping, geodesic per sounding."""
    from pyproj import Geod, Transformer

    rng = np.random.default_rng(0)
    georef = Georef.for_fixes(np.array([8.7]), np.array([167.5]))
    x, y = rng.uniform(-5e3, 5e3, pings), rng.uniform(-5e3, 5e3, pings)
    lat, lon = georef.to_wgs84(x, y)
    az, dist = rng.uniform(0, 360, pings * beams), rng.uniform(0, 4e3, pings * beams)
    to_grid = Transformer.from_crs("EPSG:4326", georef.crs, always_xy=True)
    geod = Geod(ellps="WGS84")

    def per_sounding():
        lo, la, _ = geod.fwd(np.repeat(lon, beams), np.repeat(lat, beams), az, dist)
        to_grid.transform(lo, la)

    return median_time(lambda: georef.grid_factors(x, y), repeat), median_time(per_sounding, repeat)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args()
    rows = ["| file | soundings | CRS | convergence (deg) | scale | before: median / p99 (m) | "
            "after: median / p99 (m) |", "| --- | ---: | --- | ---: | ---: | ---: | ---: |"]
    for name in sorted(FILES):
        after, before = plan_errors(REAL / name)
        s = open_path(REAL / name)
        rows.append(f"| {name} | {len(after):,} | {s.meta['crs']} | "
                    f"{s.meta['grid_convergence_deg'][0]:+.3f} | {s.meta['grid_scale'][0]:.5f} | "
                    f"{np.median(before):.3f} / {np.percentile(before, 99):.3f} | "
                    f"{np.median(after):.2e} / {np.percentile(after, 99):.2e} |")
    factors_s, geodesic_s = cost(args.repeat)
    rows += ["", "Cost of placing 4,000 pings x 400 beams (median of "
             f"{args.repeat}): PROJ factors per ping {factors_s * 1e3:.1f} ms; geodesic and "
             f"projection per sounding {geodesic_s * 1e3:.0f} ms. Both are exact to the "
             "millimetre at 4 km; the factors keep the soundings in the vehicle frame."]
    rows += ["", "| file | depth below sonar (m) | NN spacing (m) | old cell (m) | old fill | "
             "auto cell (m) | auto fill | auto d (m) |",
             "| --- | ---: | ---: | ---: | ---: | ---: | "
             "---: | ---: |"]
    for name in sorted(FILES):
        rows.append(grid_row(name))
    save_table("placement", "Soundings on the projected grid against a geodesic from the fix", rows)


def grid_row(name: str) -> str:
    """One file's old and auto grid cells and how full each grid is."""
    from scipy.spatial import cKDTree

    from bathyslam.products import grid_depth
    from bathyslam.scales import SwathGeometry, grid_cell, submap_scales

    s = open_path(REAL / name)
    world = s.world_soundings(s.provided_poses)
    spacing = np.median(cKDTree(world[:, :2]).query(world[:, :2], k=2)[0][:, 1])
    g = SwathGeometry.of(s)
    old = 0.05 * (100.0 if name.endswith(".gsf") else 10.0)  # vendor_deep / vendor_shallow
    new = grid_cell(g)
    fill = [grid_depth(world, c, (0.0, 0.0)).filled() for c in (old, new)]
    return (f"| {name} | {g.depth_m:.1f} | {spacing:.3f} | {old:g} | {fill[0]:.3f} | {new:g} | "
            f"{fill[1]:.3f} | {submap_scales(g)[1]:g} |")


if __name__ == "__main__":
    main()

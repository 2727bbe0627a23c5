"""Read speed and memory of the auvlib reader on an Antarctica-sized .cereal file.

    .venv/bin/python benchmarks/bench_io.py [--pings 78000] [--beams 500] [--repeat 3]

Writes a synthetic archive of that size with the writer into a temporary folder (~1.5 GB),
reads it in fresh processes, reports median read time and peak RSS against the size of the
soundings as float64, then deletes the file. Targets on 2 cores: under 60 s, peak RSS under
3x the soundings. Appends the table to benchmarks/results/io.md.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from results_table import save_table

ROOT = Path(__file__).resolve().parents[1]
CHILD = """
import resource, sys, time
from bathyslam.io.auvlib import read_auvlib
t0 = time.perf_counter()
s = read_auvlib(sys.argv[1])
print(time.perf_counter() - t0, s.n_pings, s.n_soundings,
      resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
"""


def write_file(path: Path, pings: int, beams: int) -> float:
    """A survey-like archive: a line of pings, a fan of beams per ping over a wavy seabed."""
    from bathyslam.geometry import euler_to_matrix, make_poses
    from bathyslam.io.auvlib import write_auvlib

    rng = np.random.default_rng(0)
    t = 1.5e9 + np.arange(pings) * 1.0
    heading = np.cumsum(rng.normal(0, 0.01, pings))
    pos = np.column_stack([np.cumsum(2 * np.cos(heading)), np.cumsum(2 * np.sin(heading)),
                           np.full(pings, -150.0)])
    poses = make_poses(euler_to_matrix(0.01 * np.sin(t), 0.01 * np.cos(t), heading), pos)
    angle = np.linspace(-1.0, 1.0, beams)
    offsets = np.arange(pings + 1, dtype=np.int64) * beams
    start = time.perf_counter()
    chunk = 2000
    # the writer takes world beams; build them per block to keep this script's memory small
    parts = []
    for s in range(0, pings, chunk):
        e = min(s + chunk, pings)
        across = 100.0 * np.tan(angle)[None, :] * np.ones((e - s, 1))
        local = np.stack([np.zeros_like(across), across, -100.0 + np.sin(across / 7.0)], axis=-1)
        parts.append(np.einsum("pij,pbj->pbi", poses[s:e, :3, :3], local).reshape(-1, 3)
                     + np.repeat(pos[s:e], beams, axis=0))
    world = np.concatenate(parts)
    del parts
    write_auvlib(path, t, poses, world, offsets)
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pings", type=int, default=78_000)
    parser.add_argument("--beams", type=int, default=500)
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(dir=ROOT) as tmp:
        path = Path(tmp) / "antarctica_sized.cereal"
        write_s = write_file(path, args.pings, args.beams)
        size_gb = path.stat().st_size / 1e9
        runs = []
        for _ in range(args.repeat):
            out = subprocess.run([sys.executable, "-c", CHILD, str(path)], cwd=ROOT,
                                 capture_output=True, text=True, check=True).stdout.split()
            runs.append((float(out[0]), int(out[1]), int(out[2]), float(out[3])))
    soundings_mib = runs[0][2] * 24 / 2**20
    read_s = statistics.median(r[0] for r in runs)
    rss = statistics.median(r[3] for r in runs)
    row = (f"| {runs[0][1]:,} | {runs[0][2]:,} | {size_gb:.2f} | {write_s:.1f} | {read_s:.1f} | "
           f"{rss:,.0f} | {soundings_mib:,.0f} | {rss / soundings_mib:.2f} |")
    header = ("| pings | soundings | file (GB) | write (s) | read, median of "
              f"{args.repeat} (s) | peak RSS (MiB) | soundings float64 (MiB) | RSS / soundings |\n"
              "| ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |\n")
    save_table("io", "auvlib reader (2 cores)", [header.rstrip(), row])


if __name__ == "__main__":
    main()

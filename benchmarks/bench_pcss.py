"""PCSS kernel timing on 2 cores: features per keyframe, Gamma per pair, database search.

    .venv/bin/python benchmarks/bench_pcss.py [--repeat 5]

Submaps are real keyframes of the deep demo survey (8192 points, M = 100). Feature maps are
timed in one process and as a run makes them, 50 keyframes over 2 worker processes (wall
time over keyframes; the workers forked warm, as a run's pool is). The database
search times one query against 1,000 and 10,000 stored keyframes (real keyframes cycled,
as many distinct pings) with exact scoring of every candidate and with retrieval top-10.
Writes benchmarks/results/pcss_timing.md.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import small_gicp
from scipy.spatial import cKDTree

from bathyslam.compute import ProcessExecutor, keep_freed_memory
from bathyslam.config import load_config
from bathyslam.navigation import dead_reckon
from bathyslam.pcss.buckets import PlanBuckets
from bathyslam.pcss.detector import DescriptorIndex, PairScorer, descriptor
from bathyslam.pcss.features import compute_maps
from bathyslam.pcss.nearest import nearest_cells
from bathyslam.sim.simulate import simulate
from bathyslam.submaps import build_keyframes

from results_table import median_time, save_table

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args()
    keep_freed_memory()  # as the CLI and its workers run the kernels
    cfg = load_config(ROOT / "configs/synthetic.yaml")
    survey = simulate(cfg.simulation, cfg.seed).survey
    dr = dead_reckon(survey, cfg.navigation)
    kfs, _ = build_keyframes(survey, dr.poses, dr.distance_m, cfg.submaps, cfg.seed)
    real = kfs[:50]
    rows = ["| what | median | target |", "| --- | ---: | ---: |"]
    for curvature in ("surface_variation", "quadric"):
        t = median_time(lambda: compute_maps(real[0].points, 100, curvature), args.repeat)
        rows.append(f"| features per keyframe, {curvature} (8192 points, M = 100, 1 process) | "
                    f"{1000 * t:.1f} ms | < 40 ms |")
        print(rows[-1], flush=True)
    # the maps' M = 100 self-kNN alone, by the compiled plan buckets and by the KD-trees
    # that were measured for it (small_gicp's was the maps' kNN before the buckets)
    knn = {"plan buckets (numba, the maps' own)": lambda p: PlanBuckets.of(p, 100).knn(100),
           "small_gicp KdTree": lambda p: small_gicp.KdTree(
               small_gicp.PointCloud(p), num_threads=1).batch_knn_search(p, 100),
           "scipy cKDTree": lambda p: cKDTree(p).query(p, 100, workers=1)}
    for name, search in knn.items():
        t = median_time(lambda: [search(k.points) for k in real[:10]], args.repeat) / 10
        rows.append(f"| M = 100 self-kNN per keyframe, {name} (1 process) | "
                    f"{1000 * t:.1f} ms | - |")
        print(rows[-1], flush=True)
    pool = ProcessExecutor(2)
    clouds = [k.points for k in real]
    pool.map(compute_maps, clouds[:4])  # workers started and their kernels loaded
    t = median_time(lambda: pool.map(compute_maps, clouds), args.repeat) / len(clouds)
    pool.close()
    rows.append(f"| features per keyframe, surface_variation, 2 workers (wall / keyframe) | "
                f"{1000 * t:.1f} ms | <= 20 ms |")
    print(rows[-1], flush=True)
    feats = [compute_maps(k.points, 100) for k in real]
    for search in ("grid", "exact"):
        t = median_time(lambda: [nearest_cells(f.points, search) for f in feats[:20]],
                        args.repeat) / 20
        rows.append(f"| nearest-pairing cells per keyframe, {search} search (made with its "
                    f"maps) | {1000 * t:.2f} ms | - |")
        print(rows[-1], flush=True)
    # the pairs a run scores: keyframes of other passes, within a crop's width in DR (most
    # overlap in part, many points far from the other crop); and neighbours along the track
    xy = np.array([k.pose[:2, 3] for k in kfs])
    near = [(i, j) for i in range(len(kfs)) for j in range(i - 10)
            if np.linalg.norm(xy[i] - xy[j]) < 200.0]
    loops = [near[k] for k in np.random.default_rng(0).permutation(len(near))[:40]]
    used = sorted({k for p in loops for k in p})
    loop_feats = {k: compute_maps(kfs[k].points, 100) for k in used}
    for what, pairs, table in (("track neighbours", [(i, i + 1) for i in range(20)], feats),
                               ("loop candidates", loops, loop_feats)):
        for pairing, search in (("nearest", "grid"), ("nearest", "exact"), ("all_pairs", None)):
            db = PairScorer(table, cfg.pcss.model_copy(update={
                "pairing": pairing, "nearest_search": search or "grid"}))
            [db.score(i, j) for i, j in pairs]  # per-keyframe data built once, as in a run
            t = median_time(lambda: [db.score(i, j) for i, j in pairs], args.repeat) / len(pairs)
            kind = f"{pairing}, {search} search" if search else pairing
            rows.append(f"| Gamma per pair, {kind}, {len(pairs)} {what} (per-keyframe data "
                        f"cached) | {1000 * t:.2f} ms | < 2 ms |")
            print(rows[-1], flush=True)
    # database search for one query: candidate selection, optional descriptor retrieval,
    # then exact Gamma of every remaining candidate. Stored keyframes cycle the real ones, so
    # each scored pair costs what a real one does while memory stays small.
    db = PairScorer(feats, cfg.pcss.model_copy(update={"pairing": "all_pairs"}))
    descs = np.array([descriptor(f.maps) for f in feats])
    rng = np.random.default_rng(0)
    for size in (1_000, 10_000):
        index = DescriptorIndex()
        for n in range(size):
            index.add(descs[n % len(real)] * (1 + 0.01 * rng.standard_normal(descs.shape[1])))
        query = descs[0]
        eligible = np.arange(size)
        index.query(query, eligible, 10)  # a running detector has its index built already
        for top_k in (0, 10):
            def search():
                ids = index.query(query, eligible, top_k) if top_k else eligible
                return [db.score(int(i) % len(real), 0) for i in ids]

            t = median_time(search, max(1, args.repeat // 2) if not top_k else args.repeat)
            what = f"retrieval top-{top_k}" if top_k else "exact, every candidate"
            rows.append(f"| search {size:,} keyframes, {what} (all_pairs) | {t:.3f} s | "
                        f"{'sublinear' if top_k else '-'} |")
            print(rows[-1], flush=True)
    save_table("pcss_timing", "PCSS timing (2 cores)", rows)


if __name__ == "__main__":
    main()

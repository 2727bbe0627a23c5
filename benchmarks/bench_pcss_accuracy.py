"""PCSS accuracy on the built-in surveys: AP for {nearest, all_pairs} x {surface_variation,
quadric} under the paper's protocol and the position-free protocol.

    .venv/bin/python benchmarks/bench_pcss_accuracy.py [--spacing-deep 20] [--spacing-shallow 2.5]

Keyframes are denser than the demo's so that each protocol has >= 100 positive pairs.
Writes benchmarks/results/pcss_accuracy.md.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from bathyslam.compute import executor
from bathyslam.config import ComputeConfig, load_config
from bathyslam.evaluation.loops import average_precision, balanced_pairs, position_free_scores
from bathyslam.navigation import dead_reckon
from bathyslam.pcss.detector import FeatureCache, PairScorer
from bathyslam.sim.simulate import simulate
from bathyslam.submaps import build_keyframes

from results_table import save_table

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--spacing-deep", type=float, default=20.0)
    parser.add_argument("--spacing-shallow", type=float, default=2.5)
    args = parser.parse_args()
    rows = ["| survey | pairing | curvature | positives / negatives | AP paper protocol | AP position-free |",
            "| --- | --- | --- | ---: | ---: | ---: |"]
    for name, path, spacing in (("deep", "configs/synthetic.yaml", args.spacing_deep),
                                ("shallow", "configs/synthetic_shallow.yaml", args.spacing_shallow)):
        cfg = load_config(ROOT / path, [f"submaps.keyframe_spacing_m={spacing}"])
        survey = simulate(cfg.simulation, cfg.seed).survey
        dr = dead_reckon(survey, cfg.navigation)
        kfs, _ = build_keyframes(survey, dr.poses, dr.distance_m, cfg.submaps, cfg.seed,
                                 breaks=dr.jumps)
        pings = np.array([k.ping for k in kfs])
        truth_xy = survey.true_poses[pings, :2, 3]
        pairs, labels = balanced_pairs(truth_xy, pings, cfg.submaps.crop_half_size_m,
                                       cfg.pcss.exclude_recent_pings,
                                       np.random.default_rng([cfg.seed, 8]), max_per_class=400)
        for curvature in ("surface_variation", "quadric"):
            pcss = cfg.pcss.model_copy(update={"curvature": curvature})
            with executor(ComputeConfig()) as pool:
                feats = pool.map(FeatureCache(pcss), [k.points for k in kfs])
            for pairing in ("nearest", "all_pairs"):
                p = pcss.model_copy(update={"pairing": pairing})
                scorer = PairScorer(feats, p)
                paper = np.array([scorer.score(int(i), int(j)).gamma for i, j in pairs])
                free = position_free_scores(feats, np.array([k.position for k in kfs]), pairs, p)
                rows.append(f"| {name} | {pairing} | {curvature} | {int(labels.sum())} / "
                            f"{int((labels == 0).sum())} | {average_precision(paper, labels):.3f} | "
                            f"{average_precision(free, labels):.3f} |")
                print(rows[-1], flush=True)
    save_table("pcss_accuracy", "PCSS accuracy on the built-in surveys", rows)


if __name__ == "__main__":
    main()

"""PCSS accuracy on five terrain families: AP for {nearest with the grid search, nearest with
the exact search, all_pairs} x {surface_variation, quadric} under the paper's protocol and
the position-free protocol.

    .venv/bin/python benchmarks/bench_pcss_accuracy.py [--surveys deep,glacial]

The surveys, keyframe spacings and balanced pairs are bench_place_recognition's (the
built-in deep and shallow beds, glacial lineations, a sediment plain, and the NAVO BAG grid
under a simulated survey, skipped when ../shared is absent): keyframes are denser than the
configs' so that each protocol has >= 100 positive pairs. The grid search was chosen on
the demo surveys; the other families are where its AP is checked against the exact one.
Writes benchmarks/results/pcss_accuracy.md.
"""

from __future__ import annotations

import argparse

import numpy as np

from bathyslam.compute import executor
from bathyslam.config import ComputeConfig, load_config
from bathyslam.evaluation.loops import average_precision, position_free_scores
from bathyslam.pcss.detector import FeatureCache, PairScorer

from bench_place_recognition import ROOT, prepare_all
from results_table import save_table

SCORERS = (("nearest", "grid"), ("nearest", "exact"), ("all_pairs", None))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--surveys", default="", help="comma-separated subset of the surveys")
    args = parser.parse_args()
    wanted = set(filter(None, args.surveys.split(",")))
    base = load_config(ROOT / "configs/synthetic.yaml").pcss
    rows = ["| survey | pairing | curvature | positives / negatives | AP paper protocol | "
            "AP position-free |", "| --- | --- | --- | ---: | ---: | ---: |"]
    cases, skipped = prepare_all(wanted, 400)
    for case in cases:
        name = case.name
        positions = np.array([k.position for k in case.keyframes])
        for curvature in ("surface_variation", "quadric"):
            pcss = base.model_copy(update={"curvature": curvature})
            with executor(ComputeConfig()) as pool:
                feats = pool.map(FeatureCache(pcss), [k.points for k in case.keyframes])
            for pairing, search in SCORERS:
                p = pcss.model_copy(update={"pairing": pairing, "nearest_search": search or "grid"})
                scorer = PairScorer(feats, p)
                paper = np.array([scorer.score(int(i), int(j)).gamma for i, j in case.pairs])
                free = position_free_scores(feats, positions, case.pairs, p)
                what = f"{pairing}, {search} search" if search else pairing
                rows.append(f"| {name} | {what} | {curvature} | {int(case.labels.sum())} / "
                            f"{int((case.labels == 0).sum())} | "
                            f"{average_precision(paper, case.labels):.3f} | "
                            f"{average_precision(free, case.labels):.3f} |")
                print(rows[-1], flush=True)
    if skipped:
        rows += ["", "Skipped: " + ", ".join(skipped) + "."]
    save_table("pcss_accuracy", "PCSS accuracy on five terrain families", rows)


if __name__ == "__main__":
    main()

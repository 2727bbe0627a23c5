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

from bathyslam.config import load_config

from bench_place_recognition import ROOT, pcss_features, pcss_scores, prepare_all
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
        for curvature in ("surface_variation", "quadric"):
            pcss = base.model_copy(update={"curvature": curvature})
            feats = pcss_features(case, pcss)
            for pairing, search in SCORERS:
                p = pcss.model_copy(update={"pairing": pairing, "nearest_search": search or "grid"})
                paper, free = pcss_scores(case, p, feats)
                what = f"{pairing}, {search} search" if search else pairing
                rows.append(f"| {case.name} | {what} | {curvature} | {int(case.labels.sum())} / "
                            f"{int((case.labels == 0).sum())} | {paper:.3f} | {free:.3f} |")
                print(rows[-1], flush=True)
    if skipped:
        rows += ["", "Skipped: " + ", ".join(skipped) + "."]
    save_table("pcss_accuracy", "PCSS accuracy on five terrain families", rows)


if __name__ == "__main__":
    main()

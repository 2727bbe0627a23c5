"""The whole pipeline on both built-in surveys, with the issue's accuracy targets, and the
robustness check: 20 % false loop factors injected into each graph.

    .venv/bin/python benchmarks/bench_backend.py

Runs `configs/synthetic.yaml` (deep, the demo) and `configs/synthetic_shallow.yaml` end to
end on the SLAM core (outputs under runs/bench-backend-*), then solves each graph again with
false loops added to its kept ones (`evaluation.robustness.false_loops`, seed 0). Writes
benchmarks/results/backend.md.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from bathyslam.compute import executor
from bathyslam.config import load_config
from bathyslam.evaluation.robustness import false_loops
from bathyslam.evaluation.trajectory import ate
from bathyslam.graph import optimise
from bathyslam.mapping import correct_poses
from bathyslam.pipeline import Run

from results_table import save_table

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    rows = ["| survey | loops proposed / verified / kept | precision kept | max pose error kept "
            "(m) | "
            "ATE DR -> optimised (m) | ratio | consistency before -> after (m) | ratio | "
            "ATE with 20 % false loops (m) | wall time (s) |",
            "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for name, path in (("deep", "configs/synthetic.yaml"),
                       ("shallow", "configs/synthetic_shallow.yaml")):
        cfg = load_config(ROOT / path)
        r = Run(cfg, ROOT / "runs" / f"bench-backend-{name}")
        prep = r.prepare()
        with executor(cfg.compute) as pool:
            result = r.slam(prep, pool)
            poses = r.corrected(prep, result)
            r.evaluation(prep, result, pool, poses)
        r.mapping(prep, poses)
        rep = r.summary()
        wall = sum(s.seconds for s in rep.stages)
        kept = rep.kept_truth
        a_dr, a_opt = rep.ate_m.dr, rep.ate_m.optimised
        c_b, c_a = rep.consistency_m.dr, rep.consistency_m.optimised
        loops = result.kept_factors()
        truth, pings = r.evaluator.truth, prep.pings
        cov = np.median([e.covariance for e in loops], axis=0)
        bad = false_loops(truth[pings, :2, 3], round(0.2 * len(loops)), r.d, cov,
                          np.random.default_rng(0))
        injected = optimise(prep.dr.poses[pings], list(result.odometry), [*loops, *bad], cfg.graph,
                            absolute=result.absolute, batch=result.batch,
                            start=result.start, fixes=result.fixes)
        poses = correct_poses(prep.dr.poses, prep.dr.distance_m, pings, injected.poses)
        a_bad = ate(poses, truth)["ate_rmse_m"]
        rows.append(f"| {name} | {rep.loops_proposed} / {rep.verified} / {rep.loops_kept} | "
                    f"{kept.precision or float('nan'):.2f} | {kept.pose_error_max_m:.2f} | "
                    f"{a_dr:.2f} -> {a_opt:.2f} | "
                    f"{a_opt / a_dr:.2f} | {c_b:.3f} -> {c_a:.3f} | {c_a / c_b:.2f} | "
                    f"{a_bad:.2f} ({len(bad)} false, {a_bad / a_opt - 1:+.1%}) | {wall:.0f} |")
        print(rows[-1], flush=True)
    save_table("backend", "The back end on the built-in surveys (targets: ATE ratio <= 0.4, "
               "consistency ratio <= 0.6, no kept loop off by more than 0.1 d; false loops "
               "within 10 %)", rows)


if __name__ == "__main__":
    main()

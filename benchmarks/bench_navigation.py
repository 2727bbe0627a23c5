"""Dead-reckoning drift and runtime: Madgwick + EKF against plain DVL + gyro integration.

    .venv/bin/python benchmarks/bench_navigation.py

For the `deep` and `shallow` demo surveys and both navigation-quality presets: final and max
drift (% of distance travelled, see bathyslam.evaluation.drift), mean/max heading error, and
the runtime of each method. Writes benchmarks/results/navigation.md.
"""

from __future__ import annotations

import time
from pathlib import Path

from bathyslam.config import load_config
from bathyslam.evaluation.drift import drift_metrics
from bathyslam.navigation import dead_reckon, integrate_dvl_gyro
from bathyslam.sim.simulate import simulate

from results_table import save_table

ROOT = Path(__file__).resolve().parents[1]
SURVEYS = {"deep": "configs/synthetic.yaml", "shallow": "configs/synthetic_shallow.yaml"}


def main() -> None:
    rows = ["| survey | quality | method | final drift % | max drift % | heading err mean / max "
            "(deg) | time (s) |",
            "| --- | --- | --- | ---: | ---: | ---: | ---: |"]
    for name, path in SURVEYS.items():
        for quality in ("good", "poor"):
            cfg = load_config(ROOT / path, [f"simulation.sensors.quality={quality}"])
            sim = simulate(cfg.simulation, cfg.seed)
            survey = sim.survey
            t0 = time.perf_counter()
            dr = dead_reckon(survey, cfg.navigation)
            t1 = time.perf_counter()
            plain = integrate_dvl_gyro(survey)
            t2 = time.perf_counter()
            for method, poses, secs in (("Madgwick + EKF", dr.poses, t1 - t0),
                                        ("DVL + gyro integration", plain, t2 - t1)):
                m = drift_metrics(poses, sim.truth.poses, dr.distance_m)
                rows.append(f"| {name} | {quality} | {method} | {m['final_drift_pct']:.3f} | "
                            f"{m['max_drift_pct']:.3f} | {m['heading_error_mean_deg']:.2f} / "
                            f"{m['heading_error_max_deg']:.2f} | {secs:.1f} |")
                print(rows[-1], flush=True)
    save_table("navigation", "Dead-reckoning drift (2 cores)", rows)


if __name__ == "__main__":
    main()

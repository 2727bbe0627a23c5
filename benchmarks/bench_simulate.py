"""Time the simulator on the demo surveys and on an Antarctica-sized one (~78,000 pings).

    .venv/bin/python benchmarks/bench_simulate.py [--repeat 3] [--skip-large]

Prints a table of median wall time and peak RSS per survey and writes it to
benchmarks/results/simulate.md. Target: the Antarctica-sized survey in under 3 minutes.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
from pathlib import Path

from results_table import save_table

ROOT = Path(__file__).resolve().parents[1]
CASES = [
    ("deep demo", "configs/synthetic.yaml", []),
    ("shallow demo", "configs/synthetic_shallow.yaml", []),
    ("Antarctica-sized (deep, scale 23)", "configs/synthetic.yaml", ["simulation.scale=23"]),
]

CHILD = """
import resource, sys, time
from bathyslam.config import load_config
from bathyslam.sim.simulate import simulate
cfg = load_config(sys.argv[1], sys.argv[2:])
t0 = time.perf_counter()
s = simulate(cfg.simulation, cfg.seed).survey
print(time.perf_counter() - t0, s.n_pings, s.n_soundings,
      resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
"""


def measure(config: str, overrides: list[str]) -> tuple[float, int, int, float]:
    """Run one simulation in a fresh process: (seconds, pings, soundings, peak RSS MiB)."""
    out = subprocess.run([sys.executable, "-c", CHILD, config, *overrides], cwd=ROOT,
                         capture_output=True, text=True, check=True).stdout.split()
    return float(out[0]), int(out[1]), int(out[2]), float(out[3])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--skip-large", action="store_true")
    args = parser.parse_args()
    rows = ["| survey | pings | soundings | median time (s) | runs | peak RSS (MiB) |",
            "| --- | ---: | ---: | ---: | ---: | ---: |"]
    for name, config, overrides in CASES:
        if args.skip_large and "scale" in " ".join(overrides):
            continue
        repeat = 1 if "scale" in " ".join(overrides) else args.repeat
        runs = [measure(config, overrides) for _ in range(repeat)]
        t = statistics.median(r[0] for r in runs)
        _, pings, soundings, _ = runs[0]
        rss = max(r[3] for r in runs)
        rows.append(f"| {name} | {pings:,} | {soundings:,} | {t:.1f} | {repeat} | {rss:,.0f} |")
        print(rows[-1], flush=True)
    save_table("simulate", "Simulator timing (2 cores)", rows)


if __name__ == "__main__":
    main()

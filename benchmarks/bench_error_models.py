"""The shipped configs on every navigation error family, at both drift levels, with and without
absolute fixes: ATE against dead reckoning (issue: <= 0.35 without fixes, <= 0.15 with surface
GNSS at the start and the end).

    .venv/bin/python benchmarks/bench_error_models.py [--families gyro ...] [--levels mild]
        [--fixes none gnss usbl] [--configs synthetic antarctica] [--seed 7]
        [--set graph.heading_model=none ...] [--label NAME]

Each case simulates the demo survey (`configs/synthetic.yaml`'s, seed 7 unless --seed) with
`simulation.sensors.family` and `level` set, and fixes: none, surface GNSS at the start and
the end (`gnss`), or those plus USBL every 120 s with 5 % outliers (`usbl`). `synthetic` runs
`configs/synthetic.yaml` on it (dead reckoning from the raw sensors, in memory); `antarctica`
writes it as .cereal with its dead-reckoned navigation and fixes.csv (once, under
data/error_models/) and runs `configs/antarctica.yaml` with only the dataset's paths set. Rows
go to runs/bench-error-models/<label>.jsonl as they finish; a run over every case (no --set)
writes benchmarks/results/error_models.md.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

from results_table import save_table

from bathyslam.config import load_config
from bathyslam.pipeline import run
from bathyslam.report import RunReport

ROOT = Path(__file__).resolve().parents[1]
FAMILIES = ("compass", "gyro", "dvl_scale", "dvl_drift", "misalignment")
LEVELS = ("mild", "strong")
FIXES = {"none": [], "gnss": ["simulation.fixes.gnss=true"],
         "usbl": ["simulation.fixes.gnss=true", "simulation.fixes.usbl_interval_s=120"]}
CONFIGS = ("synthetic", "antarctica")


def case_overrides(family: str, level: str, fixes: str, seed: int) -> list[str]:
    return [f"seed={seed}", f"simulation.sensors.family={family}",
            f"simulation.sensors.level={level}", *FIXES[fixes]]


def cereal(family: str, level: str, fixes: str, seed: int) -> Path:
    """The case's .cereal export (with truth/ and fixes.csv), simulated on first use."""
    folder = ROOT / "data" / "error_models" / f"{family}-{level}-{fixes}-{seed}"
    if not (folder / "synthetic.cereal").exists():
        shutil.rmtree(folder, ignore_errors=True)
        subprocess.run([sys.executable, "-m", "bathyslam", "simulate", "configs/synthetic.yaml",
                        "--format", "auvlib", "-o", str(folder),
                        *[a for o in case_overrides(family, level, fixes, seed)
                          for a in ("--set", o)]],
                       cwd=ROOT, check=True, stdout=subprocess.DEVNULL)
    return folder


def measure(config: str, family: str, level: str, fixes: str, seed: int, extra: list[str]) -> dict:
    """One case: run the config, return the figures of its report."""
    if config == "synthetic":
        cfg = load_config(ROOT / "configs" / "synthetic.yaml",
                          [*case_overrides(family, level, fixes, seed), *extra])
    else:
        folder = cereal(family, level, fixes, seed)
        data = [f"dataset.path={folder / 'synthetic.cereal'}", f"dataset.truth={folder / 'truth'}"]
        if fixes != "none":
            data.append(f"dataset.fixes={folder / 'fixes.csv'}")
        cfg = load_config(ROOT / "configs" / "antarctica.yaml", [*data, *extra])
    run_dir = ROOT / "runs" / "bench-error-models" / f"{config}-{family}-{level}-{fixes}-{seed}"
    shutil.rmtree(run_dir, ignore_errors=True)
    t0 = time.perf_counter()
    report = run(cfg, run_dir, visualise=False)
    rep = RunReport.from_dict(report)
    graph = report["stages"].get("graph", {})
    return {"config": config, "family": family, "level": level, "fixes": fixes, "seed": seed,
            "ate_dr": rep.ate_m.dr, "ate": rep.ate_m.optimised,
            "consistency_dr": rep.consistency_m.dr, "consistency": rep.consistency_m.optimised,
            "kept": rep.loops_kept,
            "precision": rep.kept_truth.precision if rep.kept_truth else None,
            "heading": graph.get("heading"), "calibration": graph.get("calibration"),
            "fixes_factors": graph.get("fixes"), "wall_s": round(time.perf_counter() - t0, 1)}


def row(r: dict) -> str:
    ratio = r["ate"] / r["ate_dr"]
    heading, cal = r.get("heading") or {}, r.get("calibration") or {}
    return (f"| {r['config']} | {r['family']} | {r['level']} | {r['fixes']} | {r['ate_dr']:.2f} | "
            f"{r['ate']:.2f} | **{ratio:.2f}** | {r['consistency_dr']:.3f} -> "
            f"{r['consistency']:.3f} | "
            f"{r['kept']} | {heading.get('model', '-')} | {_pct(cal.get('scale'))} | "
            f"{_deg(cal.get('misalignment_deg'))} | {_pct(cal.get('swath_scale'))} |")


def _pct(v) -> str:
    return "-" if v is None else f"{100 * v:+.2f} %"


def _deg(v) -> str:
    return "-" if v is None else f"{v:+.2f}"


HEADER = ["| config | family | level | fixes | ATE DR (m) | ATE optimised (m) | ratio | "
          "consistency before -> after (m) | loops kept | heading model | DVL scale found | "
          "misalignment found (deg) | swath scale found |",
          "| --- | --- | --- | --- | ---: | ---: | ---: | ---: | ---: | --- | ---: | ---: | ---: |"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--families", nargs="+", default=list(FAMILIES), choices=FAMILIES)
    parser.add_argument("--levels", nargs="+", default=list(LEVELS), choices=LEVELS)
    parser.add_argument("--fixes", nargs="+", default=["none", "gnss"], choices=list(FIXES))
    parser.add_argument("--configs", nargs="+", default=list(CONFIGS), choices=CONFIGS)
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--set", dest="extra", nargs="+", default=[])
    parser.add_argument("--label", default="latest")
    args = parser.parse_args()
    out = ROOT / "runs" / "bench-error-models" / f"{args.label}.jsonl"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.unlink(missing_ok=True)
    rows = list(HEADER)
    print("\n".join(rows), flush=True)
    for config in args.configs:
        for family in args.families:
            for level in args.levels:
                for fixes in args.fixes:
                    r = measure(config, family, level, fixes, args.seed, args.extra)
                    with out.open("a") as fh:
                        fh.write(json.dumps(r) + "\n")
                    rows.append(row(r))
                    print(rows[-1], flush=True)
    full = (not args.extra and set(args.families) == set(FAMILIES)
            and set(args.levels) == set(LEVELS) and set(args.configs) == set(CONFIGS))
    if full:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, text=True,
                                stdout=subprocess.PIPE).stdout.strip()
        save_table("error_models", f"The shipped configs on every navigation error family "
                   f"(seed {args.seed}, commit {commit})", rows)


if __name__ == "__main__":
    main()

"""Scaling: `configs/antarctica.yaml` as shipped on an Antarctica-sized survey at 10, 30, 100 %.

    .venv/bin/python benchmarks/bench_scale.py [--data data/scale] [--fractions 10 30 100]

Each size is `configs/synthetic_antarctica.yaml` simulated at a smaller `simulation.scale`
(same preset, density and line pattern; written once as .cereal under --data and read back
through the auvlib reader), then `run configs/antarctica.yaml` (50 m keyframes, d = 100 m,
every other setting a default) with only the dataset path and its truth set, in a fresh
process and cold (an earlier run's folder, feature cache included, is removed first). A
thread samples the memory (PSS) of that process and its workers every second, so each stage
gets its wall time and its peak memory. The 10 % survey is also run with no caps
(every gated candidate scored, every loop registered: the reference the capped defaults
must match) and on a 2-worker dask LocalCluster. Writes benchmarks/results/scale.md with the
commit it ran on.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

from results_table import save_table

from bathyslam.report import RunReport

ROOT = Path(__file__).resolve().parents[1]
SIMULATED = ROOT / "configs" / "synthetic_antarctica.yaml"
CONFIG = ROOT / "configs" / "antarctica.yaml"
SCALE = {10: 1.85, 30: 6.3, 100: 23.0}  # simulation.scale giving ~10 / 30 / 100 % of the pings
STAGES = ("survey", "navigation", "submaps", "detection", "verification", "graph", "evaluation",
          "mapping", "visualisation")


def child(run_dir: str, overrides: list[str]) -> None:
    """Run the pipeline here, sampling the process tree's PSS per stage; print JSON. With
    the override `cluster=N` the run goes to a dask LocalCluster of N one-thread workers."""
    import psutil

    from bathyslam.config import load_config
    from bathyslam.pipeline import run

    cluster = [o for o in overrides if o.startswith("cluster=")]
    if cluster:
        from distributed import LocalCluster

        overrides.remove(cluster[0])
        local = LocalCluster(n_workers=int(cluster[0].split("=")[1]), threads_per_worker=1,
                             processes=True, dashboard_address=None)
        overrides += ["compute.executor=dask", f"compute.scheduler={local.scheduler_address}"]

    me = psutil.Process()
    current, peak, done = ["setup"], {}, threading.Event()

    def sample() -> None:  # PSS: pages the forked workers share with the run count once
        while not done.is_set():
            rss = 0
            for p in (me, *me.children(recursive=True)):
                try:
                    rss += p.memory_full_info().pss
                except psutil.Error:
                    pass
            peak[current[0]] = max(peak.get(current[0], 0), rss)
            time.sleep(1.0)  # reading smaps costs CPU: sparse enough not to slow the run

    def notify(event) -> None:
        if event.kind == "running" and event.text in STAGES:
            current[0] = event.text
        if event.kind == "done" or event.text in STAGES:
            print(f"[{time.strftime('%H:%M:%S')}] {event.text}"
                  f"{' done' if event.kind == 'done' else ''}", file=sys.stderr, flush=True)

    threading.Thread(target=sample, daemon=True).start()
    t0 = time.perf_counter()
    report = run(load_config(CONFIG, overrides), Path(run_dir), notify=notify)
    wall = time.perf_counter() - t0
    done.set()
    print(json.dumps({"wall_s": wall, "peak_rss": peak, "stages": report["stages"],
                      "evaluation": report["evaluation"]}))


def survey(data: Path, fraction: int) -> Path:
    """The .cereal of one size, simulated on first use."""
    folder = data / f"{fraction}pct"
    if not (folder / "synthetic_antarctica.cereal").exists():
        subprocess.run([sys.executable, "-m", "bathyslam", "simulate", str(SIMULATED), "--format",
                        "auvlib", "-o", str(folder), "--set",
                        f"simulation.scale={SCALE[fraction]}"],
                       cwd=ROOT, check=True)
    return folder


def measure(folder: Path, name: str, extra: list[str]) -> dict:
    """One row, run cold: an earlier run's folder (and its feature cache) is removed first."""
    overrides = [f"dataset.path={folder / 'synthetic_antarctica.cereal'}",
                 f"dataset.truth={folder / 'truth'}", *extra]
    run_dir = ROOT / "runs" / "bench-scale" / name
    shutil.rmtree(run_dir, ignore_errors=True)
    out = subprocess.run([sys.executable, __file__, "--child", str(run_dir), *overrides], cwd=ROOT,
                         check=True, stdout=subprocess.PIPE, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=ROOT / "data" / "scale")
    parser.add_argument("--fractions", type=int, nargs="+", default=[10, 30, 100])
    parser.add_argument("--child", nargs=argparse.REMAINDER)
    args = parser.parse_args()
    if args.child:
        return child(args.child[0], args.child[1:])
    results = []
    for fraction in args.fractions:
        folder = survey(args.data, fraction)
        cases = [("shipped", "shipped", [])]
        if fraction == 10:
            cases += [("no caps", "no-caps",
                       ["pcss.retrieval_top_k=0", "verification.max_per_query=0"]),
                      ("shipped, dask LocalCluster (2 workers)", "dask", ["cluster=2"])]
        for label, slug, extra in cases:
            print(f"{fraction} %, {label} ...", flush=True)
            results.append((fraction, label, measure(folder, f"{fraction}pct-{slug}", extra)))
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, text=True,
                            stdout=subprocess.PIPE).stdout.strip()
    save_table("scale", f"`run configs/antarctica.yaml` on Antarctica-sized surveys (2 cores, "
               f"commit {commit})", table(results))


def table(results: list) -> list[str]:
    """Three tables: time per stage, peak memory per stage, what was found and how well."""
    rows = ["| survey | run | pings | keyframes | caps: top k / per query | pairs scored | per "
            "keyframe | loops registered |" + "".join(f" {s} (s) |" for s in STAGES)
            + " total (s) | without evaluation (s) |",
            "| --- | --- |" + " ---: |" * (6 + len(STAGES) + 2)]
    for f, label, r in results:
        st = r["stages"]
        det, ver = st["detection"], st.get("verification", {})
        rows.append(f"| {f} % | {label} | {st['survey']['pings']:,} | "
                    f"{st['submaps']['keyframes']:,} | "
                    f"{det['retrieval_top_k']} / {ver.get('max_per_query', '-')} | "
                    f"{det['pairs_scored']:,} | {det['pairs_per_keyframe']:.1f} | "
                    f"{ver.get('verified', 0):,} |"
                    + "".join(f" {st[s]['seconds']:.1f} |" if s in st else " - |" for s in STAGES)
                    + f" {r['wall_s']:.0f} | "
                      f"{r['wall_s'] - st.get('evaluation', {}).get('seconds', 0):.0f} |")
    rows += ["", "Evaluation (truth only: loop labels, the paper's protocol, ATE) is not part of "
             "a run on real data, hence the last column.", "",
             "Per item, wall time over the item count (2 workers, so about half the one-core "
             "time): feature maps per keyframe, search and Gamma per pair scored, verification "
             "per loop registered.", "",
             "| survey | run | feature maps (ms / keyframe) | search + Gamma (ms / pair) | "
             "verification (ms / loop) |", "| --- | --- | ---: | ---: | ---: |"]
    for f, label, r in results:
        st = r["stages"]
        det, ver = st["detection"], st.get("verification", {})
        n_kf, pairs = st["submaps"]["keyframes"], max(det["pairs_scored"], 1)
        rows.append(f"| {f} % | {label} | {1e3 * det['feature_seconds'] / n_kf:.0f} | "
                    f"{1e3 * (det['seconds'] - det['feature_seconds']) / pairs:.1f} | "
                    f"{1e3 * ver.get('seconds_per_loop', 0):.0f} |")
    rows += ["", "Peak memory (PSS of the run and its worker processes, GiB) per stage:", "",
             "| survey | run |" + "".join(f" {s} |" for s in STAGES) + " peak |",
             "| --- | --- |" + " ---: |" * (len(STAGES) + 1)]
    for f, label, r in results:
        peak = r["peak_rss"]
        rows.append(f"| {f} % | {label} |" + "".join(
            f" {peak[s] / 2**30:.2f} |" if s in peak else " - |" for s in STAGES)
            + f" {max(peak.values()) / 2**30:.2f} |")
    rows += ["", "| survey | run | loops proposed | candidate AP | AP, paper protocol | "
             "AP, position-free | accepted by verification | kept | precision kept | "
             "ATE DR -> optimised (m) | consistency before -> after (m) |",
             "| --- | --- |" + " ---: |" * 9]
    for f, label, r in results:
        rep = RunReport.from_dict({"config": "", **r})
        precision = rep.kept_truth.precision if rep.kept_truth else None
        rows.append(f"| {f} % | {label} | {rep.loops_proposed:,} | {rep.candidate_ap:.3f} | "
                    f"{rep.paper_ap:.3f} | {rep.position_free_ap:.3f} | {rep.accepted:,} | "
                    f"{rep.loops_kept:,} | {precision or float('nan'):.2f} | "
                    f"{rep.ate_m.dr:.2f} -> {rep.ate_m.optimised:.2f} | "
                    f"{rep.consistency_m.dr:.3f} -> {rep.consistency_m.optimised:.3f} |")
    return rows


if __name__ == "__main__":
    main()

"""Loop verification back ends on the built-in surveys: small_gicp GICP, open3d GICP and
kiss-icp, all behind the same coarse search and checks.

    .venv/bin/python benchmarks/bench_registration.py [--pairs 60]

Pairs of the demo keyframes chosen by ground truth: positives closer than 0.5 d (revisits
at least `exclude_recent_pings` apart), negatives further than 2 d but inside the detector's
DR gate (pairs the detector could propose).
Error = translation of (T_true)^-1 T_measured. Writes benchmarks/results/registration.md.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from bathyslam.config import load_config
from bathyslam.navigation import dead_reckon
from bathyslam.registration import PlacedCrop, verify
from bathyslam.sim.simulate import simulate
from bathyslam.submaps import build_keyframes, full_crop

from results_table import save_table

ROOT = Path(__file__).resolve().parents[1]
METHODS = ("small_gicp", "open3d_gicp", "kiss_icp")


def pairs_by_truth(kfs, truth, dr, cfg, n: int, rng) -> tuple[list, list]:
    """Up to n positive and n negative keyframe pairs (i earlier than j)."""
    d = cfg.submaps.crop_half_size_m
    pings = np.array([k.ping for k in kfs])
    xy = truth[pings, :2, 3]
    pos, neg = [], []
    for j in range(len(kfs)):
        i = np.flatnonzero(pings[j] - pings >= cfg.pcss.exclude_recent_pings)
        dist = np.linalg.norm(xy[i] - xy[j], axis=1)
        dr_dist = np.linalg.norm(dr.poses[pings[i], :2, 3] - dr.poses[pings[j], :2, 3], axis=1)
        sigma = dr.relative_horizontal_sigma(pings[i], pings[j])
        gate = np.sqrt(2) * d + cfg.pcss.gate_sigmas * sigma
        pos += [(int(a), j) for a in i[dist < 0.5 * d]]
        neg += [(int(a), j) for a in i[(dist > 2 * d) & (dr_dist <= gate)]]
    pick = lambda x: [x[k] for k in rng.permutation(len(x))[:n]]  # noqa: E731
    return pick(pos), pick(neg)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", type=int, default=60)
    args = parser.parse_args()
    rows = ["| survey | method | positives accepted | error median / p90 / max (m) | "
            "rotation error median (deg) | negatives accepted | time per positive pair, median (s) "
            "|",
            "| --- | --- | ---: | ---: | ---: | ---: | ---: |"]
    for name, path in (("deep", "configs/synthetic.yaml"),
                       ("shallow", "configs/synthetic_shallow.yaml")):
        cfg = load_config(ROOT / path)
        d = cfg.submaps.crop_half_size_m
        sim = simulate(cfg.simulation, cfg.seed)
        survey, truth = sim.survey, sim.truth.poses
        dr = dead_reckon(survey, cfg.navigation)
        world = survey.world_soundings(dr.poses)
        kfs, _ = build_keyframes(survey, dr.poses, dr.distance_m, cfg.submaps, cfg.seed,
                                 world=world,
                                 breaks=dr.jumps)
        pos, neg = pairs_by_truth(kfs, truth, dr, cfg, args.pairs, np.random.default_rng(cfg.seed))
        crops = {k: full_crop(world, survey.ping_offsets, kfs[k].ping, kfs[k].pose, cfg.submaps,
                             breaks=dr.jumps)
                 for pair in pos + neg for k in pair}
        for method in METHODS:
            vc = cfg.verification.model_copy(update={"method": method})
            errors, rot, times, false_acc = [], [], [], 0
            for group, pairs in (("pos", pos), ("neg", neg)):
                for i, j in pairs:
                    ki, kj = kfs[i], kfs[j]
                    gate = cfg.pcss.gate_sigmas * dr.relative_horizontal_sigma(
                        np.array([ki.ping]), kj.ping)[0]
                    t0 = time.perf_counter()
                    v = verify(PlacedCrop.from_world(crops[i], ki.pose),
                               PlacedCrop.from_world(crops[j], kj.pose), float(gate), cfg=vc,
                               half_size_m=d)
                    if group == "pos":  # a full registration; negatives mostly stop early
                        times.append(time.perf_counter() - t0)
                    if not v.accepted:
                        continue
                    if group == "neg":
                        false_acc += 1
                        continue
                    E = np.linalg.solve(np.linalg.solve(truth[ki.ping], truth[kj.ping]), v.T)
                    errors.append(np.linalg.norm(E[:3, 3]))
                    rot.append(np.degrees(np.arccos(np.clip((np.trace(E[:3, :3]) - 1) / 2, -1, 1))))
            e = np.array(errors) if errors else np.array([np.nan])
            rows.append(f"| {name} | {method} | {len(errors)} / {len(pos)} | "
                        f"{np.median(e):.3f} / {np.percentile(e, 90):.3f} / {e.max():.3f} | "
                        f"{np.median(rot) if rot else float('nan'):.3f} | {false_acc} / {len(neg)} "
                        f"| "
                        f"{np.median(times):.3f} |")
            print(rows[-1], flush=True)
    save_table("registration", "Loop verification back ends on the built-in surveys", rows)


if __name__ == "__main__":
    main()

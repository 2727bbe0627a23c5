"""Place recognition on terrain it was not tuned on: AP per terrain family x protocol x method,
with the position-free mode's settings chosen leave-one-family-out.

    .venv/bin/python benchmarks/bench_place_recognition.py [--quick] [--surveys deep,glacial]

Surveys: the built-in deep and shallow beds (family `fractal`), glacial lineations,
a sediment plain and the NAVO BAG grid under a simulated survey (family `real grid`; skipped
when ../shared/data/real is absent). Per survey: the paper's balanced pairs (positive < 0.5 d,
negative > 2 d apart, true positions) on keyframes denser than the configs'. Protocols:
`paper` scores the crops where DR put them; `position-free` shifts each crop so its keyframe
sits at x = y = 0 (what a vehicle whose DR drifted by more than d sees); the place score
uses the DR positions in the paper protocol only as a prior (shifts within sqrt(2) d of where
DR put the crops). For each family held
out, the place mode's settings are the ones with the best worst-case AP over the other
families' surveys; its AP on the held-out family is then reported. Timings: median per pair
with each keyframe's data prepared once, and per keyframe for that preparation.
Writes benchmarks/results/place_recognition.md.
"""

from __future__ import annotations

import argparse
import itertools
import statistics
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bathyslam.compute import executor
from bathyslam.config import ComputeConfig, PlaceConfig, load_config
from bathyslam.evaluation.baselines import ScanContext, SiftKeypoints
from bathyslam.evaluation.loops import average_precision, balanced_pairs, position_free_scores
from bathyslam.extras import available
from bathyslam.navigation import dead_reckon
from bathyslam.pcss.detector import FeatureCache, PairScorer
from bathyslam.pcss.place import PlaceScorer
from bathyslam.sim.simulate import simulate
from bathyslam.submaps import build_keyframes

from results_table import save_table

ROOT = Path(__file__).resolve().parents[1]
BAG = ROOT.parent / "shared/data/real/JD211_public_Release_1-4_UTM.bag"
# family, survey, config, keyframe spacing (m): denser than the configs', for >= 100 positives
SURVEYS = [("fractal", "deep", "configs/synthetic.yaml", 20.0),
           ("fractal", "shallow", "configs/synthetic_shallow.yaml", 2.5),
           ("glacial", "glacial", "configs/synthetic_glacial.yaml", 20.0),
           ("plain", "plain", "configs/synthetic_plain.yaml", 20.0),
           ("real grid", "bag", "configs/synthetic_bag.yaml", 16.0)]
# cells 48 was measured too (AP within 0.004 of 32, 13 ms per pair: over the 5 ms budget)
GRID = {"cells": (24, 32), "highpass_frac": (0.0, 0.1, 0.25), "min_overlap": (0.3, 0.5)}
QUICK_GRID = {"cells": (32,), "highpass_frac": (0.0, 0.25), "min_overlap": (0.5,)}


@dataclass(frozen=True)
class Case:
    """One survey's keyframes and the protocol's pairs."""

    family: str
    name: str
    d: float
    keyframes: list
    pairs: np.ndarray
    labels: np.ndarray


def prepare(family: str, name: str, path: str, spacing: float, per_class: int) -> Case:
    overrides = [f"submaps.keyframe_spacing_m={spacing}"]
    if name == "bag":
        overrides.append(f"simulation.terrain.grid_path={BAG}")
    cfg = load_config(ROOT / path, overrides)
    sim = simulate(cfg.simulation, cfg.seed)
    survey = sim.survey
    dr = dead_reckon(survey, cfg.navigation)
    kfs, _ = build_keyframes(survey, dr.poses, dr.distance_m, cfg.submaps, cfg.seed,
                                 breaks=dr.jumps)
    pings = np.array([k.ping for k in kfs])
    pairs, labels = balanced_pairs(sim.truth.poses[pings, :2, 3], pings,
                                   cfg.submaps.crop_half_size_m, cfg.pcss.exclude_recent_pings,
                                   np.random.default_rng([cfg.seed, 8]), max_per_class=per_class)
    return Case(family, name, cfg.submaps.crop_half_size_m, kfs, pairs, labels)


def prepare_all(wanted: set[str], per_class: int) -> tuple[list[Case], list[str]]:
    """The cases of SURVEYS named in `wanted` (all if empty), and those skipped, with why."""
    cases, skipped = [], []
    for family, name, path, spacing in SURVEYS:
        if wanted and name not in wanted:
            continue
        if name == "bag" and not BAG.exists():
            skipped.append(f"{name} ({BAG} not found)")
            continue
        print(f"preparing {name} ...", flush=True)
        cases.append(prepare(family, name, path, spacing, per_class))
    return cases, skipped


def place_scores(case: Case, cfg: PlaceConfig, *, centred: bool) -> tuple[np.ndarray, float, float]:
    """Place-mode scores of the case's pairs; seconds per keyframe (preparation) and per pair.
    `centred` moves each crop so its keyframe is at x = y = 0; otherwise (the paper protocol)
    the crops lie where DR put them and a match may move them by at most sqrt(2) d, the
    distance at which crops can share ground (as the detector's gate)."""
    clouds = [kf.points - np.r_[kf.position[:2], 0.0] if centred else kf.points
              for kf in case.keyframes]
    scorer = PlaceScorer(clouds, cfg, half_size_m=case.d)
    ids = np.unique(case.pairs)
    t0 = time.perf_counter()
    for k in ids:
        scorer.grid(int(k))
    t_kf = (time.perf_counter() - t0) / len(ids)
    prior = {} if centred else {"relative": np.eye(4), "within_m": np.sqrt(2) * case.d}
    scores, times = [], []
    for i, j in case.pairs:
        t0 = time.perf_counter()
        scores.append(scorer.match(int(i), int(j), **prior).score)
        times.append(time.perf_counter() - t0)
    return np.array(scores), t_kf, statistics.median(times)


def pcss_features(case: Case, cfg) -> list:
    """The feature maps of the case's keyframes with PcssConfig `cfg`, on all cores."""
    with executor(ComputeConfig()) as pool:
        return pool.map(FeatureCache(cfg), [k.points for k in case.keyframes])


def pcss_scores(case: Case, cfg, feats: list | None = None) -> tuple[float, float]:
    """AP of PCSS with `cfg` in both protocols (`feats`: the case's maps, if made already)."""
    feats = pcss_features(case, cfg) if feats is None else feats
    scorer = PairScorer(feats, cfg)
    paper = np.array([scorer.score(int(i), int(j)).gamma for i, j in case.pairs])
    free = position_free_scores(feats, np.array([k.position for k in case.keyframes]),
                                case.pairs, cfg)
    return average_precision(paper, case.labels), average_precision(free, case.labels)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="2 settings, 100 pairs per class")
    parser.add_argument("--surveys", default="", help="comma-separated subset of the surveys")
    args = parser.parse_args()
    grid = QUICK_GRID if args.quick else GRID
    settings = [PlaceConfig(**dict(zip(grid, values)))
                for values in itertools.product(*grid.values())]
    wanted = set(filter(None, args.surveys.split(",")))
    cases, skipped = prepare_all(wanted, 100 if args.quick else 400)
    pcss_cfg = load_config(ROOT / "configs/synthetic.yaml").pcss
    ap = {}  # (setting index, survey) -> AP position-free
    timing = {}
    for s, cfg in enumerate(settings):
        for case in cases:
            scores, t_kf, t_pair = place_scores(case, cfg, centred=True)
            ap[s, case.name] = average_precision(scores, case.labels)
            timing[s, case.name] = (t_kf, t_pair)
            print(f"{cfg.model_dump()} {case.name}: AP {ap[s, case.name]:.3f}, "
                  f"{1000 * t_pair:.2f} ms/pair", flush=True)

    def best(train: list[str]) -> int:
        return max(range(len(settings)), key=lambda s: (min(ap[s, n] for n in train),
                                                        np.mean([ap[s, n] for n in train])))

    rows = ["| family | survey | positives / negatives | PCSS paper | PCSS position-free | "
            "place, held out: paper | place, held out: position-free | place setting "
            "(chosen on the other families) | Scan Context | SIFT | place ms / pair | "
            "place ms / keyframe |", "| --- | --- | ---: |" + " ---: |" * 8 + " ---: |"]
    has_sift = available("cv2")
    for case in cases:
        train = [c.name for c in cases if c.family != case.family] or [case.name]
        s = best(train)
        cfg = settings[s]
        paper, _, _ = place_scores(case, cfg, centred=False)
        pcss_paper, pcss_free = pcss_scores(case, pcss_cfg)
        b_sc = average_precision(ScanContext(case.d).score_pairs(case.keyframes, case.pairs),
                                 case.labels)
        b_sift = (average_precision(SiftKeypoints(case.d).score_pairs(case.keyframes, case.pairs),
                                    case.labels) if has_sift else float("nan"))
        t_kf, t_pair = timing[s, case.name]
        rows.append(f"| {case.family} | {case.name} | {int(case.labels.sum())} / "
                    f"{int((case.labels == 0).sum())} | {pcss_paper:.3f} | {pcss_free:.3f} | "
                    f"{average_precision(paper, case.labels):.3f} | {ap[s, case.name]:.3f} | "
                    f"cells {cfg.cells}, high-pass {cfg.highpass_frac}, overlap "
                    f"{cfg.min_overlap} | {b_sc:.3f} | {b_sift:.3f} | {1000 * t_pair:.2f} | "
                    f"{1000 * t_kf:.1f} |")
        print(rows[-1], flush=True)
    chosen = settings[best([c.name for c in cases])]
    rows += ["", f"Chosen on every survey (the shipped `pcss.place` defaults should be this): "
             f"cells {chosen.cells}, high-pass {chosen.highpass_frac}, overlap "
             f"{chosen.min_overlap}, yaw +-{chosen.yaw_deg} deg in {chosen.yaw_step_deg} deg "
             "steps.",
             "", "Position-free AP of every setting (rows) on every survey:", "",
             "| setting | " + " | ".join(c.name for c in cases) + " |",
             "| --- |" + " ---: |" * len(cases)]
    for s, cfg in enumerate(settings):
        cells = " | ".join(f"{ap[s, c.name]:.3f}" for c in cases)
        rows.append(f"| cells {cfg.cells}, high-pass {cfg.highpass_frac}, overlap "
                    f"{cfg.min_overlap} | {cells} |")
    if skipped:
        rows += ["", "Skipped: " + "; ".join(skipped)]
    save_table("place_recognition" + ("_quick" if args.quick else ""),
               "Place recognition, leave one terrain family out", rows)


if __name__ == "__main__":
    main()

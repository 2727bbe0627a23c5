"""`benchmark CONFIG...`: the paper's comparison on any survey, in one command.

Per survey: the keyframes of its config, the paper's balanced pairs (positive < 0.5 d,
negative > 2 d, apart in time), every method scored on exactly those pairs: PCSS as
configured, the ablations (square vs cylinder crop, a single ping without accumulation, one
feature map alone, means or variances alone, nearest vs all_pairs, surface variation vs
quadric), the position-free place score and the baselines (Scan Context, SIFT keypoints,
MapClosures when installed). Then the SLAM table: the SLAM core as it runs, and every
method's top DR-frame candidates (as many as PCSS proposes) through the same core
(verification and graph).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from bathyslam.compute import executor
from bathyslam.config import BathySlamConfig, PcssConfig
from bathyslam.errors import BathyslamError
from bathyslam.evaluation.baselines import baselines
from bathyslam.evaluation.loops import (average_precision, balanced_pairs, plot_pr,
                                        position_free_similarities)
from bathyslam.outputs import write_json, write_text
from bathyslam.pcss.detector import FeatureCache, detect, score_pairs
from bathyslam.pcss.features import MAP_NAMES
from bathyslam.pcss.place import PlaceScorer
from bathyslam.pcss.similarity import Similarity
from bathyslam.dataset import open_survey
from bathyslam.evaluation.evaluator import RunEvaluator
from bathyslam.pipeline import Prepared, Run
from bathyslam.stage_log import Notify
from bathyslam.submaps import build_keyframes

# PCSS ablations that re-weigh the six S of the configured run: name -> maps summed into Gamma
MAP_SUBSETS = {
    "PCSS geometry maps only": ("G_mu", "G_var"),
    "PCSS normal maps only": ("N_mu", "N_var"),
    "PCSS curvature maps only": ("C_mu", "C_var"),
    "PCSS means only": ("G_mu", "N_mu", "C_mu"),
    "PCSS variances only": ("G_var", "N_var", "C_var"),
}
QUICK_PAIRS, FULL_PAIRS = 30, 400
# a single ping's crop holds tens of points (< M = 100); pings with fewer score -inf
SINGLE_PING_M = 30


def _pcss_scores(keyframes, pcss_cfg, pairs, pool, feats=None):
    """(pairs, 6) S of a PCSS configuration under the paper's protocol and position-free,
    feature seconds per keyframe (wall time over the pool, computed afresh: no disk cache),
    score seconds per pair (paper protocol), and the features."""
    t0 = time.perf_counter()
    if feats is None:
        feats = pool.map(FeatureCache(pcss_cfg), [kf.points for kf in keyframes])
    t_feat = (time.perf_counter() - t0) / max(len(keyframes), 1)
    t0 = time.perf_counter()
    S = score_pairs(pairs, feats, pcss_cfg, pool)
    t_pair = (time.perf_counter() - t0) / max(len(pairs), 1)
    positions = np.array([kf.position for kf in keyframes])
    free = position_free_similarities(feats, positions, pairs, pcss_cfg, pool)
    return S, free, t_feat, t_pair, feats


def _place_scores(keyframes, cfg, pairs: np.ndarray, d: float):
    """The place score of each pair under the paper's protocol (crops where DR put them,
    shifts within sqrt(2) d of that: the distance at which crops share ground) and
    position-free (any shift), seconds per keyframe and pair."""
    scorer = PlaceScorer([kf.points for kf in keyframes], cfg, half_size_m=d)
    t0 = time.perf_counter()
    for k in np.unique(pairs):
        scorer.grid(int(k))
    t_feat = (time.perf_counter() - t0) / max(len(np.unique(pairs)), 1)
    t0 = time.perf_counter()
    free = np.array([scorer.match(int(i), int(j)).score for i, j in pairs])
    t_pair = (time.perf_counter() - t0) / max(len(pairs), 1)
    paper = np.array([scorer.match(int(i), int(j), relative=np.eye(4),
                                   within_m=np.sqrt(2) * d).score for i, j in pairs])
    return paper, free, t_feat, t_pair


def _rebuilt(run: Run, prep: Prepared, **submaps) -> tuple[list, np.ndarray]:
    """Keyframes with other submap settings, and the index of each original keyframe in them
    (by ping; -1 where the variant has no keyframe there)."""
    cfg = run.config.submaps.model_copy(update=submaps)
    kfs, _ = build_keyframes(prep.survey, prep.dr.poses, prep.dr.distance_m, cfg, run.config.seed,
                             world=prep.world_dr, breaks=prep.dr.jumps)
    where = {kf.ping: k for k, kf in enumerate(kfs)}
    return kfs, np.array([where.get(int(p), -1) for p in prep.pings])


def detector_table(run: Run, prep: Prepared, pairs: np.ndarray, pool, quick: bool
                   ) -> dict[str, dict]:
    """Scores, AP and timing of every method on `pairs` (keyframe ids of `prep`)."""
    cfg, keyframes = run.config.pcss, prep.keyframes
    out: dict[str, dict] = {}

    def add(name, scores, free, t_feat, t_pair, total=None):
        if total is None:
            total = t_feat * len(keyframes) + t_pair * len(pairs)
        out[name] = {"scores": np.asarray(scores, float), "free_scores": np.asarray(free, float),
                     "feature_s_per_keyframe": t_feat, "score_s_per_pair": t_pair, "total_s": total}

    S, F, tf, tp, feats = _pcss_scores(keyframes, cfg, pairs, pool)
    add(f"PCSS ({cfg.pairing}, {cfg.curvature}, {run.config.submaps.crop})", S.sum(axis=1),
        F.sum(axis=1), tf, tp)
    for name, maps in MAP_SUBSETS.items():
        cols = [MAP_NAMES.index(m) for m in maps]
        add(name, S[:, cols].sum(axis=1), F[:, cols].sum(axis=1), tf, tp)
    other_pairing = "all_pairs" if cfg.pairing == "nearest" else "nearest"
    S2, F2, _, tp2, _ = _pcss_scores(keyframes, cfg.model_copy(update={"pairing": other_pairing}),
                                     pairs, pool, feats)  # the same feature maps
    add(f"PCSS pairing {other_pairing}", S2.sum(axis=1), F2.sum(axis=1), tf, tp2)
    other_curv = "quadric" if cfg.curvature == "surface_variation" else "surface_variation"
    S3, F3, tf3, tp3, _ = _pcss_scores(keyframes, cfg.model_copy(update={"curvature": other_curv}),
                                       pairs, pool)
    add(f"PCSS curvature {other_curv}", S3.sum(axis=1), F3.sum(axis=1), tf3, tp3)
    other_crop = "cylinder" if run.config.submaps.crop == "square" else "square"
    for name, update in ((f"PCSS crop {other_crop}", {"crop": other_crop}),
                         (f"PCSS single ping (no accumulation, M = {SINGLE_PING_M})",
                          {"half_window_pings": 0, "min_points": SINGLE_PING_M + 1})):
        kfs, idx = _rebuilt(run, prep, **update)
        ok = (idx[pairs[:, 0]] >= 0) & (idx[pairs[:, 1]] >= 0)
        m = cfg.model_copy(update={"neighbours": min(cfg.neighbours, SINGLE_PING_M)}) \
            if "single" in name else cfg
        Sv, Fv, tfv, tpv, _ = _pcss_scores(kfs, m, idx[pairs[ok]], pool)
        scores, free = np.full(len(pairs), -np.inf), np.full(len(pairs), -np.inf)
        scores[ok], free[ok] = Sv.sum(axis=1), Fv.sum(axis=1)
        add(name, scores, free, tfv, tpv)
    d = run.d
    add("place (position-free NCC)", *_place_scores(keyframes, cfg.place, pairs, d))
    for baseline, install in baselines(d):
        if install:
            out[baseline.name] = {"not_installed": install}
            continue
        t0 = time.perf_counter()
        scores = baseline.score_pairs(keyframes, pairs)
        total = time.perf_counter() - t0
        # computed around each keyframe, rotation-invariant: position-free by construction
        add(baseline.name, scores, scores, float("nan"), total / max(len(pairs), 1), total)
    return out


class FixedProposals:
    """A `window.Detector` that proposes given pairs whatever the estimate (one method's top
    candidates), gated as PCSS's are and scored with that method's score, every one a loop."""

    threshold = -np.inf

    def __init__(self, proposals: dict[tuple[int, int], float], cfg: PcssConfig,
                 half_size_m: float) -> None:
        self.proposals, self.cfg, self.half_size_m = proposals, cfg, half_size_m
        self.by_query: dict[int, list[int]] = {}
        for match, query in sorted(proposals):
            self.by_query.setdefault(query, []).append(match)

    def add_keyframes(self, keyframes, pool=None, progress=None) -> list:
        return []

    def candidates(self, q: int, xy: np.ndarray, sigma_m) -> tuple[np.ndarray, np.ndarray]:
        ids = np.array(self.by_query.get(q, []), dtype=np.int64)
        return ids, np.sqrt(2) * self.half_size_m + self.cfg.gate_sigmas * sigma_m(ids)

    def beyond(self, q: int, xy: np.ndarray, sigma_m, *, sigmas: float, limit: int
               ) -> tuple[np.ndarray, np.ndarray]:
        """None: the proposals are all there is."""
        return np.zeros(0, dtype=np.int64), np.zeros(0)

    def score(self, pairs: np.ndarray, pool=None, transform=None) -> list[Similarity]:
        return [Similarity(gamma=self.proposals[(int(i), int(q))], S=np.zeros(6))
                for i, q in pairs]


def _slam_row(run: Run, prep: Prepared, evaluator: RunEvaluator, pool, *, name: str,
              detector=None) -> dict:
    """One method's loops through the SLAM core (verification, graph) and the map, in a run
    folder of its own; ATE and consistency. A method's fixed proposals go through alone
    (without the core's place search)."""
    config = run.config if detector is None else run.config.model_copy(update={
        "pcss": run.config.pcss.model_copy(update={"place_search": False})})
    row = Run(config, run.run_dir / name)
    result = row.slam(prep, pool, detector=detector)
    mapped = row.mapping(prep, row.corrected(prep, result))
    return {"loops_proposed": int(sum(r.is_loop for r in result.loops)),
            "loops_kept": int(result.graph.kept.sum()),
            "ate_rmse_m": evaluator.ate_rmse_m(mapped.poses),
            "consistency_mean_m": mapped.after.mean_m,
            "dr_ate_rmse_m": evaluator.ate_rmse_m(prep.dr.poses),
            "dr_consistency_mean_m": mapped.before.mean_m}


def slam_table(run: Run, prep: Prepared, evaluator: RunEvaluator, pool, quick: bool
               ) -> dict[str, dict]:
    """The SLAM core as it runs (PCSS, searching in its current estimate), then every
    method (PCSS too) given the same DR-frame candidates and proposing its top ones, as
    many as PCSS proposes there (the strongest 20 with --quick), through the same core."""
    cfg = run.config
    rows = {} if quick else {"PCSS, online search": _slam_row(run, prep, evaluator, pool,
                                                                 name="slam-online")}
    features = pool.map(FeatureCache(cfg.pcss), [kf.points for kf in prep.keyframes])
    dr = prep.dr
    cand = detect(prep.keyframes, features, cfg.resolved().pcss,
                  lambda ids, q: dr.relative_horizontal_sigma(prep.pings[ids], int(prep.pings[q])),
                  run.d, window_pings=cfg.submaps.half_window_pings, pool=pool)
    n_loops = sum(p.is_loop for p in cand)
    if quick:
        n_loops = min(n_loops, 20)
    pairs = np.array([[p.match, p.query] for p in cand], dtype=np.int64).reshape(-1, 2)
    methods = {"PCSS": np.array([p.similarity.gamma for p in cand])}
    if len(pairs):
        place = PlaceScorer([kf.points for kf in prep.keyframes], cfg.pcss.place, half_size_m=run.d)
        methods["place (position-free NCC)"] = np.array([place.match(int(i), int(j)).score
                                                         for i, j in pairs])
    for baseline, install in baselines(run.d):
        if not install:
            methods[baseline.name] = (baseline.score_pairs(prep.keyframes, pairs) if len(pairs)
                                      else np.zeros(0))
    for name, scores in methods.items():
        ranked = np.argsort(-scores, kind="stable")[:n_loops]
        # a score of 0: the method found nothing
        top = ranked[scores[ranked] > 0] if name != "PCSS" else ranked
        proposals = {(int(pairs[k, 0]), int(pairs[k, 1])): float(scores[k]) for k in top}
        slug = name.split(" ")[0].lower()
        rows[name] = _slam_row(run, prep, evaluator, pool, name=f"slam-{slug}",
                               detector=FixedProposals(proposals, cfg.pcss, run.d))
    return rows


def benchmark(configs: list[BathySlamConfig], out_dir: Path, quick: bool = False,
              notify: Notify | None = None, command: str = "") -> dict:
    """Run every method on every survey; write benchmark.md, benchmark.json, pr_<survey>.png.
    `command` (the command line that made it) goes into the report."""
    out_dir.mkdir(parents=True, exist_ok=True)
    results: dict = {"quick": quick, "command": command, "surveys": {}}
    for config in configs:
        name = config.name
        config = config.model_copy(update={"mapping": config.mapping.model_copy(
            update={"write_ply": False})})  # keeps the name; the PLY maps are not needed here
        opened = open_survey(config)
        if opened.truth is None:
            results["surveys"][name] = {"error": "no ground truth: the protocol needs it"}
            continue
        run = Run(config, out_dir / name, notify)
        prep = run.prepare(opened)
        evaluator = RunEvaluator(run.config, opened.truth.poses, prep.pings)
        rng = np.random.default_rng([config.seed, 8])
        pairs, labels = balanced_pairs(opened.truth.poses[prep.pings, :2, 3], prep.pings, run.d,
                                       config.pcss.exclude_recent_pings, rng,
                                       max_per_class=QUICK_PAIRS if quick else FULL_PAIRS)
        if not len(pairs):
            results["surveys"][name] = {"error": "no revisit: no keyframe pair satisfies the "
                                        "paper's protocol (positive < 0.5 d, "
                                        f"{config.pcss.exclude_recent_pings} pings apart)"}
            continue
        with executor(config.compute) as pool:
            methods = detector_table(run, prep, pairs, pool, quick)
            slam = slam_table(run, prep, evaluator, pool, quick)
        curves = {k: (m["scores"], labels) for k, m in methods.items() if "scores" in m}
        plot_pr(curves, out_dir / f"pr_{name}.png", f"loop detection on {name}, paper protocol")
        free = {k: (m["free_scores"], labels) for k, m in methods.items() if "scores" in m}
        plot_pr(free, out_dir / f"pr_{name}_position_free.png",
                f"loop detection on {name}, position-free")
        for m in methods.values():
            if "scores" in m:
                m["ap"] = average_precision(m.pop("scores"), labels)
                m["ap_position_free"] = average_precision(m.pop("free_scores"), labels)
        results["surveys"][name] = {"positives": int(labels.sum()),
                                    "negatives": int((labels == 0).sum()),
                                    "methods": methods, "slam": slam}
    if not any("methods" in v for v in results["surveys"].values()):
        raise BathyslamError("nothing to benchmark: " + "; ".join(
            f"{name}: {v['error']}" for name, v in results["surveys"].items()))
    write_json(out_dir / "benchmark.json", results)
    write_text(out_dir / "benchmark.md", report_markdown(results))
    return results


def report_markdown(results: dict) -> str:
    """AP table (methods x surveys), timing table, SLAM table."""
    surveys = {k: v for k, v in results["surveys"].items() if "methods" in v}
    names = list(dict.fromkeys(m for s in surveys.values() for m in s["methods"]))
    lines = ["# Loop detection benchmark" + (" (quick)" if results["quick"] else ""), ""]
    if results.get("command"):
        lines += [f"`{results['command']}` (AP and SLAM numbers are deterministic; timings are "
                  "not)", ""]
    lines += [f"Not benchmarked: {name} ({v['error']})." for name, v in results["surveys"].items()
              if "error" in v]
    lines += ["## Average precision, the paper's balanced protocol", "",
              "paper: pairs scored as the paper does (PCSS's nearest pairing compares the crops",
              "in the DR frame, so it sees the DR positions); position-free: every crop shifted",
              "so its keyframe sits at x = y = 0, what a vehicle whose DR drifted by more than d",
              "sees. The baselines work around each keyframe and are rotation-invariant, so both",
              "columns are the same for them.", "",
              "| method | " + " | ".join(f"{s} ({v['positives']} + {v['negatives']}): paper | "
                                        f"{s}: position-free" for s, v in surveys.items()) + " |",
              "| --- |" + " ---: | ---: |" * len(surveys)]
    for m in names:
        cells = []
        for s in surveys.values():
            e = s["methods"].get(m, {})
            if "not_installed" in e:
                cells += [f"not installed: `{e['not_installed']}`", "-"]
            elif "ap" in e:
                cells += [f"{e['ap']:.3f}", f"{e['ap_position_free']:.3f}"]
            else:
                cells += ["-", "-"]
        lines.append(f"| {m} | " + " | ".join(cells) + " |")
    lines += ["", "## Timing (wall time on this machine; baselines describe and score in one step)",
              "",
              "| survey | method | feature time per keyframe (ms) | score time per pair (ms) | "
              "total (s) |",
              "| --- | --- | ---: | ---: | ---: |"]
    for s, v in surveys.items():
        for m, e in v["methods"].items():
            if "ap" in e:
                ft = e["feature_s_per_keyframe"]
                lines.append(f"| {s} | {m} | "
                             f"{'-' if ft is None or ft != ft else f'{1000 * ft:.1f}'} | "
                             f"{1000 * e['score_s_per_pair']:.2f} | {e['total_s']:.1f} |")
    lines += ["", "## SLAM: each method's loops through the same verification and graph", "",
              "| survey | loops from | proposed | kept | ATE RMSE (m) | consistency (m) |",
              "| --- | --- | ---: | ---: | ---: | ---: |"]
    for s, v in surveys.items():
        first = next(iter(v["slam"].values()))
        lines.append(f"| {s} | dead reckoning | - | - | {first['dr_ate_rmse_m']:.2f} | "
                     f"{first['dr_consistency_mean_m']:.3f} |")
        for m, e in v["slam"].items():
            lines.append(f"| {s} | {m} | {e['loops_proposed']} | {e['loops_kept']} | "
                         f"{e['ate_rmse_m']:.2f} | {e['consistency_mean_m']:.3f} |")
    return "\n".join(lines) + "\n"

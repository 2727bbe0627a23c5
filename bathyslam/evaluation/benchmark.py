"""`benchmark CONFIG...`: the paper's comparison on any survey, in one command.

Per survey: the keyframes of its config, the paper's balanced pairs (positive < 0.5 d,
negative > 2 d, apart in time), every method scored on exactly those pairs: PCSS as
configured, the ablations (square vs cylinder crop, a single ping without accumulation, one
feature map alone, means or variances alone, nearest vs all_pairs, surface variation vs
quadric) and the baselines (Scan Context, SIFT keypoints, MapClosures when installed). Then
the SLAM table: the full pipeline with PCSS loops and with each baseline's loops (its top
candidates, as many as PCSS proposes) through the same verification and graph.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Callable

import numpy as np

from bathyslam.compute import executor
from bathyslam.config import BathySlamConfig
from bathyslam.errors import BathyslamError
from bathyslam.evaluation.baselines import baselines
from bathyslam.evaluation.loops import (average_precision, balanced_pairs, plot_pr,
                                        position_free_similarities)
from bathyslam.outputs import write_json, write_text
from bathyslam.pcss.detector import FeatureCache, ScoredPair, score_pairs
from bathyslam.pcss.features import MAP_NAMES
from bathyslam.pipeline import Run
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
SINGLE_PING_M = 30  # a single ping's crop holds tens of points (< M = 100); pings with fewer score -inf
Notify = Callable[[str, "dict | None"], None]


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
    return S, position_free_similarities(feats, positions, pairs, pcss_cfg, pool), t_feat, t_pair, feats


def _rebuilt(run: Run, **submaps) -> tuple[list, np.ndarray]:
    """Keyframes with other submap settings, and the index of each original keyframe in them
    (by ping; -1 where the variant has no keyframe there)."""
    cfg = run.config.submaps.model_copy(update=submaps)
    kfs, _ = build_keyframes(run.data, run.dr.poses, run.dr.distance_m, cfg, run.config.seed,
                             world=run.world_dr)
    where = {kf.ping: k for k, kf in enumerate(kfs)}
    return kfs, np.array([where.get(int(p), -1) for p in run.pings])


def detector_table(run: Run, pairs: np.ndarray, pool, quick: bool) -> dict[str, dict]:
    """Scores, AP and timing of every method on `pairs` (keyframe ids of `run`)."""
    cfg = run.config.pcss
    out: dict[str, dict] = {}

    def add(name, scores, free, t_feat, t_pair, total=None):
        if total is None:
            total = t_feat * len(run.keyframes) + t_pair * len(pairs)
        out[name] = {"scores": np.asarray(scores, float), "free_scores": np.asarray(free, float),
                     "feature_s_per_keyframe": t_feat, "score_s_per_pair": t_pair, "total_s": total}

    S, F, tf, tp, feats = _pcss_scores(run.keyframes, cfg, pairs, pool)
    add(f"PCSS ({cfg.pairing}, {cfg.curvature}, {run.config.submaps.crop})", S.sum(axis=1),
        F.sum(axis=1), tf, tp)
    for name, maps in MAP_SUBSETS.items():
        cols = [MAP_NAMES.index(m) for m in maps]
        add(name, S[:, cols].sum(axis=1), F[:, cols].sum(axis=1), tf, tp)
    other_pairing = "all_pairs" if cfg.pairing == "nearest" else "nearest"
    S2, F2, _, tp2, _ = _pcss_scores(run.keyframes, cfg.model_copy(update={"pairing": other_pairing}),
                                     pairs, pool, feats)  # the same feature maps
    add(f"PCSS pairing {other_pairing}", S2.sum(axis=1), F2.sum(axis=1), tf, tp2)
    other_curv = "quadric" if cfg.curvature == "surface_variation" else "surface_variation"
    S3, F3, tf3, tp3, _ = _pcss_scores(run.keyframes, cfg.model_copy(update={"curvature": other_curv}),
                                       pairs, pool)
    add(f"PCSS curvature {other_curv}", S3.sum(axis=1), F3.sum(axis=1), tf3, tp3)
    other_crop = "cylinder" if run.config.submaps.crop == "square" else "square"
    for name, update in ((f"PCSS crop {other_crop}", {"crop": other_crop}),
                         (f"PCSS single ping (no accumulation, M = {SINGLE_PING_M})",
                          {"half_window_pings": 0, "min_points": SINGLE_PING_M + 1})):
        kfs, idx = _rebuilt(run, **update)
        ok = (idx[pairs[:, 0]] >= 0) & (idx[pairs[:, 1]] >= 0)
        m = cfg.model_copy(update={"neighbours": min(cfg.neighbours, SINGLE_PING_M)}) \
            if "single" in name else cfg
        Sv, Fv, tfv, tpv, _ = _pcss_scores(kfs, m, idx[pairs[ok]], pool)
        scores, free = np.full(len(pairs), -np.inf), np.full(len(pairs), -np.inf)
        scores[ok], free[ok] = Sv.sum(axis=1), Fv.sum(axis=1)
        add(name, scores, free, tfv, tpv)
    d = run.d
    for baseline, install in baselines(d):
        if install:
            out[baseline.name] = {"not_installed": install}
            continue
        t0 = time.perf_counter()
        scores = baseline.score_pairs(run.keyframes, pairs)
        total = time.perf_counter() - t0
        # computed around each keyframe, rotation-invariant: position-free by construction
        add(baseline.name, scores, scores, float("nan"), total / max(len(pairs), 1), total)
    return out


def _slam_row(run: Run, pairs: list[ScoredPair], pool, out_dir: Path) -> dict:
    """Verification, graph and map of one set of proposed loops; ATE and consistency."""
    run.run_dir = out_dir
    out_dir.mkdir(parents=True, exist_ok=True)
    run.pairs = pairs
    run.verifications = {}
    run.verification(pool)
    run.graph()
    run.mapping()
    mp, graph = run.log.stages["mapping"], run.log.stages["graph"]
    return {"loops_proposed": int(sum(p.is_loop for p in pairs)), "loops_kept": graph["loops_kept"],
            "ate_rmse_m": mp["optimised"]["ate_rmse_m"],
            "consistency_mean_m": mp["after"]["consistency_mean_m"],
            "dr_ate_rmse_m": mp["dr"]["ate_rmse_m"],
            "dr_consistency_mean_m": mp["before"]["consistency_mean_m"]}


def slam_table(run: Run, pool, out_dir: Path, quick: bool) -> dict[str, dict]:
    """DR, PCSS loops, and each baseline's top candidates (as many as PCSS proposes, those
    it scores above 0: MapClosures and SIFT score 0 where they found no match)."""
    run.detection(pool)
    pcss_pairs = list(run.pairs)
    n_loops = sum(p.is_loop for p in pcss_pairs)
    if quick:  # the strongest few loops of each method
        n_loops = min(n_loops, 20)
        keep = set(np.argsort([-p.similarity.gamma for p in pcss_pairs])[:n_loops].tolist())
        pcss_pairs = [ScoredPair(p.query, p.match, p.similarity, p.dr_distance_m, k in keep)
                      for k, p in enumerate(pcss_pairs)]
    rows = {"PCSS": _slam_row(run, pcss_pairs, pool, out_dir / "slam-pcss")}
    cand = np.array([[p.match, p.query] for p in pcss_pairs], dtype=np.int64).reshape(-1, 2)
    d = run.d
    for baseline, install in baselines(d):
        if install:
            continue
        scores = baseline.score_pairs(run.keyframes, cand) if len(cand) else np.zeros(0)
        ranked = np.argsort(-scores, kind="stable")[:n_loops]
        top = set(ranked[scores[ranked] > 0].tolist())  # a score of 0: the method found nothing
        pairs = [ScoredPair(p.query, p.match, p.similarity, p.dr_distance_m, k in top)
                 for k, p in enumerate(pcss_pairs)]
        slug = baseline.name.split(" ")[0].lower()
        rows[baseline.name] = _slam_row(run, pairs, pool, out_dir / f"slam-{slug}")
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
        run = Run(config, out_dir / name, notify)
        run.survey()
        run.navigation()
        run.submaps()
        if run.truth is None:
            results["surveys"][name] = {"error": "no ground truth: the protocol needs it"}
            continue
        rng = np.random.default_rng([config.seed, 8])
        pairs, labels = balanced_pairs(run.truth[run.pings, :2, 3], run.pings, run.d,
                                       config.pcss.exclude_recent_pings, rng,
                                       max_per_class=QUICK_PAIRS if quick else FULL_PAIRS)
        if not len(pairs):
            results["surveys"][name] = {"error": "no revisit: no keyframe pair satisfies the "
                                        "paper's protocol (positive < 0.5 d, "
                                        f"{config.pcss.exclude_recent_pings} pings apart)"}
            continue
        with executor(config.compute) as pool:
            methods = detector_table(run, pairs, pool, quick)
            slam = slam_table(run, pool, out_dir / name, quick)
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
        lines += [f"`{results['command']}` (AP and SLAM numbers are deterministic; timings are not)", ""]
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
    lines += ["", "## Timing (wall time on this machine; baselines describe and score in one step)", "",
              "| survey | method | feature time per keyframe (ms) | score time per pair (ms) | total (s) |",
              "| --- | --- | ---: | ---: | ---: |"]
    for s, v in surveys.items():
        for m, e in v["methods"].items():
            if "ap" in e:
                ft = e["feature_s_per_keyframe"]
                lines.append(f"| {s} | {m} | {'-' if ft is None or ft != ft else f'{1000 * ft:.1f}'} | "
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

"""The orchestrator: survey -> DR -> keyframes -> loops -> verification -> graph -> map -> outputs.

`run` is a list of named stages; each is timed into `report.json` and shown as it runs.
Every output goes through `outputs.atomic_path`, so a failed run leaves earlier files intact.
"""

from __future__ import annotations

import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np

from bathyslam.compute import executor
from bathyslam.config import BathySlamConfig, dump_config
from bathyslam.evaluation.drift import drift_metrics
from bathyslam.evaluation.loops import (balanced_pairs, evaluate, pair_labels, plot_pr,
                                        position_free_scores)
from bathyslam.evaluation.trajectory import trajectory_metrics
from bathyslam.graph import odometry_edges, optimise, write_g2o, Edge
from bathyslam.io import open_survey
from bathyslam.loop_table import write_loops_csv
from bathyslam.mapping import consistency, correct_poses, plot_maps, survey_lines, write_ply
from bathyslam.navigation import dead_reckon
from bathyslam.outputs import write_json, write_text
from bathyslam.pcss.detector import FeatureCache, detect
from bathyslam.registration import verify_loops
from bathyslam.submaps import build_keyframes, full_crop
from bathyslam.summary import survey_summary
from bathyslam.trajectory_io import write_tum

STAGES = ("survey", "navigation", "submaps", "detection", "verification", "graph", "mapping",
          "visualisation")
Notify = Callable[[str, "dict | None"], None]


class StageLog:
    """Times each stage, records what it produced and tells `notify` as stages start/end."""

    def __init__(self, notify: Notify | None = None) -> None:
        self.stages: dict[str, dict[str, Any]] = {}
        self.notify = notify or (lambda name, entry: None)

    @contextmanager
    def stage(self, name: str) -> Iterator[dict[str, Any]]:
        entry: dict[str, Any] = {"status": "running"}
        self.stages[name] = entry
        self.notify(name, None)
        start = time.perf_counter()
        yield entry
        entry["seconds"] = round(time.perf_counter() - start, 3)
        entry["status"] = "done"
        self.notify(name, entry)

    def progress(self, stage: str, what: str) -> Callable[[int, int], None]:
        return lambda k, n: self.notify(f"{stage}: {what} {k}/{n}", None)


@dataclass
class Truth:
    """Ground truth at the keyframes, for labelling and scoring loops."""

    poses: np.ndarray  # (P, 4, 4) per ping
    kf_pings: np.ndarray

    def relative(self, i: int, j: int) -> np.ndarray:
        return np.linalg.solve(self.poses[self.kf_pings[i]], self.poses[self.kf_pings[j]])


def run(config: BathySlamConfig, run_dir: Path, visualise: bool = True,
        notify: Notify | None = None, stop_after: str | None = None) -> dict[str, Any]:
    """Run the stages on the configured survey, writing into `run_dir`.

    `notify(stage, entry)` is called when a stage starts (entry None) and ends;
    `stop_after` names the last stage to run (e.g. "detection" for `loops`).
    """
    run_dir.mkdir(parents=True, exist_ok=True)
    write_text(run_dir / "config.yaml", dump_config(config))
    log = StageLog(notify)
    last = STAGES.index(stop_after) if stop_after else len(STAGES) - 1
    d = config.submaps.crop_half_size_m
    report: dict[str, Any] = {"config": config.name, "run_dir": str(run_dir)}

    with log.stage("survey") as entry:
        survey = open_survey(config)
        report["survey"] = survey_summary(survey)
        entry.update(pings=survey.n_pings, soundings=survey.n_soundings)
        truth_poses = survey.true_poses
        if truth_poses is not None:
            write_tum(run_dir / "trajectory_truth.tum", survey.ping_time_s, truth_poses)

    with log.stage("navigation") as entry:
        dr = dead_reckon(survey, config.navigation)
        write_tum(run_dir / "trajectory_dr.tum", survey.ping_time_s, dr.poses)
        entry.update(mode=dr.mode, distance_m=round(float(dr.distance_m[-1]), 2))
        if truth_poses is not None:
            entry.update(drift_metrics(dr.poses, truth_poses, dr.distance_m))

    with log.stage("submaps") as entry:
        world_dr = survey.world_soundings(dr.poses)
        keyframes, skipped = build_keyframes(survey, dr.poses, dr.distance_m, config.submaps,
                                             config.seed, world=world_dr)
        entry.update(keyframes=len(keyframes), skipped_too_few_points=skipped)
    pings = np.array([kf.ping for kf in keyframes], dtype=np.int64)
    truth = Truth(truth_poses, pings) if truth_poses is not None else None

    def gate_sigma(ids: np.ndarray, q: int) -> np.ndarray:
        return dr.relative_horizontal_sigma(pings[ids], int(pings[q]))

    with executor(config.compute) as pool:
        with log.stage("detection") as entry:
            db, pairs, labels, true_dist = _detect(config, run_dir, keyframes, truth, gate_sigma,
                                                   pool, log, entry)
        verifications: dict = {}
        if last >= STAGES.index("verification") and config.verification.enabled:
            with log.stage("verification") as entry:
                def crop_of(k: int) -> np.ndarray:
                    kf = keyframes[k]
                    return full_crop(world_dr, survey.ping_offsets, kf.ping, kf.pose, config.submaps)

                def max_shift(i: int, j: int) -> float:
                    return float(config.pcss.gate_sigmas * gate_sigma(np.array([i]), j)[0])

                verifications = verify_loops(pairs, keyframes, crop_of, max_shift,
                                             config.verification, d, pool,
                                             log.progress("verification", "loop"))
                entry.update(_verification_summary(pairs, verifications, labels, truth, d))
    if last < STAGES.index("graph"):
        write_loops_csv(run_dir / "loops.csv", pairs, keyframes, true_dist, labels, verifications,
                        _pose_errors(pairs, verifications, truth))
        return _finish(report, log, run_dir, last)

    accepted = [n for n, v in verifications.items() if v.accepted]
    with log.stage("graph") as entry:
        kf_dr = dr.poses[pings]
        odometry = odometry_edges(kf_dr, pings, dr.relative_covariance, config.graph)
        loops = [Edge(pairs[n].match, pairs[n].query, verifications[n].T,
                      verifications[n].covariance) for n in accepted]
        result = optimise(kf_dr, odometry, loops, config.graph)
        write_g2o(run_dir / "graph.g2o", odometry, loops, result.poses)
        weights = dict(zip(accepted, result.loop_weights.tolist()))
        entry.update(keyframes=len(keyframes), odometry_factors=len(odometry),
                     loop_factors=len(loops), initial_error=result.initial_error,
                     final_error=result.final_error,
                     loops_down_weighted=int(np.sum(result.loop_weights < 0.5)))
    write_loops_csv(run_dir / "loops.csv", pairs, keyframes, true_dist, labels, verifications,
                    _pose_errors(pairs, verifications, truth), weights)

    with log.stage("mapping") as entry:
        poses = correct_poses(dr.poses, dr.distance_m, pings, result.poses)
        write_tum(run_dir / "trajectory_optimized.tum", survey.ping_time_s, poses)
        world_opt = survey.world_soundings(poses)
        entry.update(_map_outputs(config, run_dir, survey, dr, world_dr, world_opt))
        if truth_poses is not None:
            delta = 10 * config.submaps.keyframe_spacing_m
            entry["dr"] = trajectory_metrics(dr.poses, truth_poses, dr.distance_m, delta)
            entry["optimised"] = trajectory_metrics(poses, truth_poses, dr.distance_m, delta)

    if visualise and last >= STAGES.index("visualisation"):
        with log.stage("visualisation") as entry:
            from bathyslam.viz import write_recording

            rrd = write_recording(
                run_dir / "recording.rrd", world_dr, world_opt,
                {"dr": dr.poses[:, :3, 3], "optimised": poses[:, :3, 3],
                 **({"truth": truth_poses[:, :3, 3]} if truth_poses is not None else {})},
                result.poses[:, :3, 3], _loop_edges(pairs, verifications),
                config.mapping.recording_points, config.seed)
            entry.update(path=str(rrd), megabytes=round(rrd.stat().st_size / 2**20, 1))
    return _finish(report, log, run_dir, last)


def _finish(report: dict, log: StageLog, run_dir: Path, last: int) -> dict:
    report["stages"] = log.stages
    report["skipped_stages"] = [s for s in STAGES[:last + 1] if s not in log.stages]
    write_json(run_dir / "report.json", report)
    return report


def _detect(config, run_dir, keyframes, truth, gate_sigma, pool, log, entry):
    """PCSS features once per keyframe, candidates, Gamma; with truth, labels, PR and AP."""
    cfg, d = config.pcss, config.submaps.crop_half_size_m
    cache = FeatureCache(cfg, run_dir / "cache" / "features")
    t0 = time.perf_counter()
    features = pool.map(cache, [kf.points for kf in keyframes],
                        progress=log.progress("detection", "feature maps"))
    entry["feature_seconds"] = round(time.perf_counter() - t0, 3)
    db, pairs = detect(keyframes, features, cfg, gate_sigma, d,
                       progress=log.progress("detection", "keyframe"))
    entry.update(pairs_scored=len(pairs), loops=int(sum(p.is_loop for p in pairs)))
    if truth is None or not pairs:
        return db, pairs, None, None
    truth_xy = truth.poses[truth.kf_pings, :2, 3]
    q, m = np.array([[p.query, p.match] for p in pairs]).T
    true_dist = np.linalg.norm(truth_xy[q] - truth_xy[m], axis=1)
    labels = pair_labels(true_dist, d)
    scores = np.array([p.similarity.gamma for p in pairs])
    entry["candidates"] = evaluate(scores, labels, cfg.score_threshold)
    rng = np.random.default_rng([config.seed, 8])
    proto, proto_labels = balanced_pairs(truth_xy, truth.kf_pings, d, cfg.exclude_recent_pings, rng)
    curves = {"detector candidates": (scores, labels)}
    if len(proto):
        s_paper = np.array([db.score(int(i), int(j)).gamma for i, j in proto])
        s_free = position_free_scores(db, proto, cfg)
        entry["paper_protocol"] = evaluate(s_paper, proto_labels, cfg.score_threshold)
        entry["position_free_protocol"] = evaluate(s_free, proto_labels, cfg.score_threshold)
        curves = {"paper protocol": (s_paper, proto_labels),
                  "position-free protocol": (s_free, proto_labels), **curves}
    plot_pr(curves, run_dir / "pr_curve.png", f"PCSS {cfg.pairing}, {cfg.curvature} ({config.name})")
    return db, pairs, labels, true_dist


def _pose_errors(pairs, verifications, truth: Truth | None) -> dict[int, float]:
    """Translation error of each registered pair's measured relative pose against truth."""
    if truth is None:
        return {}
    return {n: float(np.linalg.norm(np.linalg.solve(truth.relative(pairs[n].match, pairs[n].query),
                                                    v.T)[:3, 3]))
            for n, v in verifications.items() if np.isfinite(v.rmse_m)}


def _verification_summary(pairs, verifications, labels, truth, d: float) -> dict:
    """Counts by verdict and reason; with truth, the accepted loops' labels and errors."""
    accepted = [n for n, v in verifications.items() if v.accepted]
    reasons: dict[str, int] = {}
    for v in verifications.values():
        if not v.accepted:
            key = v.reason.split(" ")[0] + " " + v.reason.split(" ")[1]
            reasons[key] = reasons.get(key, 0) + 1
    out: dict[str, Any] = {"verified": len(verifications), "accepted": len(accepted),
                           "rejected": len(verifications) - len(accepted), "reasons": reasons,
                           "seconds_per_loop": round(float(np.mean([v.seconds for v in
                                                                    verifications.values()])), 4)
                           if verifications else 0.0}
    if truth is not None and accepted:
        err = _pose_errors(pairs, {n: verifications[n] for n in accepted}, truth)
        e = np.array(list(err.values()))
        lab = labels[accepted]
        out.update(accepted_positive=int(np.sum(lab == 1)), accepted_negative=int(np.sum(lab == 0)),
                   accepted_precision=float(np.mean(lab[lab >= 0] == 1)) if np.any(lab >= 0) else None,
                   pose_error_median_m=float(np.median(e)), pose_error_max_m=float(e.max()),
                   accepted_error_over_0p1d=int(np.sum(e > 0.1 * d)))
    return out


def _map_outputs(config, run_dir, survey, dr, world_dr, world_opt) -> dict:
    """Consistency before/after, the depth/consistency PNG and the two PLY maps."""
    d = config.submaps.crop_half_size_m
    cell = config.mapping.cell_frac * d
    lines = survey_lines(dr.poses, dr.distance_m, config.mapping, d)
    before = consistency(world_dr, lines, survey.ping_offsets, cell)
    after = consistency(world_opt, lines, survey.ping_offsets, cell)
    plot_maps(world_dr, world_opt, before, after, run_dir / "map_before_after.png",
              f"{config.name}: map before and after loop closure")
    if config.mapping.write_ply:
        write_ply(run_dir / "map_before.ply", world_dr)
        write_ply(run_dir / "map_after.ply", world_opt)
    return {"survey_lines": int(lines.max()) + 1, "cell_m": cell,
            "before": before.metrics(), "after": after.metrics()}


def _loop_edges(pairs, verifications):
    from bathyslam.viz import LoopEdge

    edges = []
    for n, p in enumerate(pairs):
        if not p.is_loop:
            continue
        v = verifications.get(n)
        edges.append(LoopEdge(p.query, p.match, "loop" if v is None else
                              ("accepted" if v.accepted else "rejected"), p.similarity.gamma,
                              v.fitness if v is not None else float("nan")))
    return edges

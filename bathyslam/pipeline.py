"""The orchestrator: survey -> DR -> keyframes -> loops -> graph -> map -> outputs.

`run` is a list of named steps; each is timed into `report.json`. Stages this version does
not provide yet are listed as such in the report and on the terminal.
"""

from __future__ import annotations

import time
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np

from bathyslam.compute import executor
from bathyslam.config import BathySlamConfig, dump_config
from bathyslam.evaluation.loops import (balanced_pairs, evaluate, pair_labels, plot_pr,
                                        position_free_scores)
from bathyslam.evaluation.drift import drift_metrics
from bathyslam.io import open_survey
from bathyslam.navigation import dead_reckon
from bathyslam.outputs import write_json, write_text
from bathyslam.pcss.detector import FeatureCache, detect, write_loops_csv
from bathyslam.submaps import build_keyframes
from bathyslam.summary import survey_summary
from bathyslam.trajectory_io import write_tum

PLANNED_STAGES = ("survey", "navigation", "submaps", "detection", "verification", "graph",
                  "mapping", "visualisation")


class StageLog:
    """Times each stage, records what it produced and tells `notify` as stages start/end."""

    def __init__(self, notify: Callable[[str, dict | None], None] | None = None) -> None:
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

    def unavailable(self) -> list[str]:
        return [s for s in PLANNED_STAGES if s not in self.stages]


def run(config: BathySlamConfig, run_dir: Path, visualise: bool = True,
        notify: Callable[[str, dict | None], None] | None = None,
        stop_after: str | None = None) -> dict[str, Any]:
    """Run every available stage on the configured survey, writing into `run_dir`.

    `notify(stage, entry)` is called when a stage starts (entry None) and ends;
    `stop_after` names the last stage to run (e.g. "detection" for `loops`).
    """
    run_dir.mkdir(parents=True, exist_ok=True)
    write_text(run_dir / "config.yaml", dump_config(config))
    log = StageLog(notify)
    planned = PLANNED_STAGES[:PLANNED_STAGES.index(stop_after) + 1] if stop_after else PLANNED_STAGES

    # survey: read or simulate
    with log.stage("survey") as entry:
        survey = open_survey(config)
        summary = survey_summary(survey)
        entry.update(pings=survey.n_pings, soundings=survey.n_soundings)
        if survey.true_poses is not None:
            write_tum(run_dir / "trajectory_truth.tum", survey.ping_time_s, survey.true_poses)

    # navigation: dead-reckoned pose and covariance per ping
    with log.stage("navigation") as entry:
        dr = dead_reckon(survey, config.navigation)
        write_tum(run_dir / "trajectory_dr.tum", survey.ping_time_s, dr.poses)
        entry.update(mode=dr.mode, distance_m=round(float(dr.distance_m[-1]), 2))
        if survey.true_poses is not None:
            entry.update(drift_metrics(dr.poses, survey.true_poses, dr.distance_m))

    # submaps: keyframes every spacing_m, +-n pings accumulated, cropped and sampled
    with log.stage("submaps") as entry:
        keyframes, skipped = build_keyframes(survey, dr.poses, dr.distance_m, config.submaps,
                                             config.seed)
        entry.update(keyframes=len(keyframes), skipped_too_few_points=skipped)

    # detection: PCSS features once per keyframe, candidates, Gamma, evaluation
    with log.stage("detection") as entry:
        entry.update(detect_and_evaluate(config, run_dir, survey, dr, keyframes, log.notify))

    report = {
        "config": config.name,
        "run_dir": str(run_dir),
        "survey": summary,
        "stages": log.stages,
        "not_yet_available": [s for s in log.unavailable() if s in planned],
        "visualisation_requested": visualise,
    }
    write_json(run_dir / "report.json", report)
    return report


def detect_and_evaluate(config: BathySlamConfig, run_dir: Path, survey, dr, keyframes,
                        notify: Callable[[str, dict | None], None]) -> dict[str, Any]:
    """Run the detector, write loops.csv and, with ground truth, evaluate (PR, AP, plot)."""
    cfg, d = config.pcss, config.submaps.crop_half_size_m
    cache = FeatureCache(cfg, run_dir / "cache" / "features")
    t0 = time.perf_counter()
    with executor(config.compute) as pool:
        features = pool.map(cache, [kf.points for kf in keyframes],
                            progress=lambda k, n: notify(f"detection: feature maps {k}/{n}", None))
    feature_s = time.perf_counter() - t0
    pings = np.array([kf.ping for kf in keyframes], dtype=np.int64)

    def gate_sigma(ids: np.ndarray, q: int) -> np.ndarray:
        return dr.relative_horizontal_sigma(pings[ids], int(pings[q]))

    db, pairs = detect(keyframes, features, cfg, gate_sigma, d,
                       progress=lambda k, n: notify(f"detection: keyframe {k}/{n}", None))
    out: dict[str, Any] = {"pairs_scored": len(pairs), "loops": int(sum(p.is_loop for p in pairs)),
                           "feature_seconds": round(feature_s, 3)}
    if survey.true_poses is None or not pairs:
        write_loops_csv(run_dir / "loops.csv", pairs, keyframes)
        return out
    truth_xy = survey.true_poses[pings, :2, 3]
    q, m = np.array([[p.query, p.match] for p in pairs]).T
    true_dist = np.linalg.norm(truth_xy[q] - truth_xy[m], axis=1)
    labels = pair_labels(true_dist, d)
    write_loops_csv(run_dir / "loops.csv", pairs, keyframes, true_dist, labels)
    scores = np.array([p.similarity.gamma for p in pairs])
    out["candidates"] = evaluate(scores, labels, cfg.score_threshold)
    # the paper's protocol (balanced pairs) and its position-free variant
    rng = np.random.default_rng([config.seed, 8])
    proto, proto_labels = balanced_pairs(truth_xy, np.array(pings), d, cfg.exclude_recent_pings, rng)
    curves = {"detector candidates": (scores, labels)}
    if len(proto):
        s_paper = np.array([db.score(int(i), int(j)).gamma for i, j in proto])
        s_free = position_free_scores(db, proto, cfg)
        out["paper_protocol"] = evaluate(s_paper, proto_labels, cfg.score_threshold)
        out["position_free_protocol"] = evaluate(s_free, proto_labels, cfg.score_threshold)
        curves = {"paper protocol": (s_paper, proto_labels),
                  "position-free protocol": (s_free, proto_labels), **curves}
    plot_pr(curves, run_dir / "pr_curve.png",
            f"PCSS {cfg.pairing}, {cfg.curvature} ({config.name})")
    return out

"""The orchestrator: survey -> DR -> keyframes -> loops -> verification -> graph -> map -> outputs.

`Run` holds a run's state and has one method per stage, each timed into `report.json` and
shown as it runs; `run()` calls them in order. Benchmarks and tests call the stages
themselves to experiment between them (e.g. inject false loops before the graph). Every
output goes through `outputs.atomic_path`, so a failed run leaves earlier files intact.
"""

from __future__ import annotations

import time
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np

from bathyslam.compute import executor
from bathyslam.config import BathySlamConfig, dump_config
from bathyslam.errors import BathyslamError
from bathyslam.evaluation.drift import drift_metrics
from bathyslam.evaluation.loops import (balanced_pairs, evaluate, pair_labels, plot_pr,
                                        position_free_scores)
from bathyslam.evaluation.trajectory import ate, trajectory_metrics
from bathyslam.graph import Edge, GraphResult, odometry_edges, optimise, write_g2o
from bathyslam.io import open_survey
from bathyslam.loop_table import write_loops_csv
from bathyslam.mapping import consistency, correct_poses, plot_maps, survey_lines, write_map_ply
from bathyslam.navigation import dead_reckon
from bathyslam.outputs import write_json, write_text
from bathyslam.products import write_products
from bathyslam.pcss.detector import FeatureCache, detect, score_pairs
from bathyslam.registration import verify_loops
from bathyslam.submaps import build_keyframes, full_crop
from bathyslam.summary import survey_summary
from bathyslam.trajectory_io import write_tum

STAGES = ("survey", "navigation", "submaps", "detection", "verification", "graph", "refinement",
          "mapping", "visualisation")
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
        """A (done, total) callback that tells `notify` the count, elapsed time and ETA."""
        start = time.perf_counter()

        def report(k: int, n: int) -> None:
            elapsed = time.perf_counter() - start
            eta = f", ETA {elapsed / k * (n - k):.0f} s" if k else ""
            self.notify(f"{stage}: {what} {k:,}/{n:,} ({elapsed:.0f} s{eta})", None)
        return report


class Run:
    """One run's state; each stage method fills in what the later ones need."""

    def __init__(self, config: BathySlamConfig, run_dir: Path, notify: Notify | None = None):
        self.config, self.run_dir = config, Path(run_dir)
        self.log = StageLog(notify)
        self.d = config.submaps.crop_half_size_m
        self.report: dict[str, Any] = {"config": config.name, "run_dir": str(run_dir)}
        self.verifications: dict = {}
        self.accepted: list[int] = []
        self.result: GraphResult | None = None
        self.labels = self.true_dist = self.protocol = None
        self.run_dir.mkdir(parents=True, exist_ok=True)
        write_text(self.run_dir / "config.yaml", dump_config(config))

    # --- stages -----------------------------------------------------------------------
    def survey(self) -> None:
        with self.log.stage("survey") as entry:
            self.data = open_survey(self.config)
            if self.data.n_soundings == 0 and self.data.n_pings >= 2:
                raise BathyslamError(f"{self.data.meta.get('source', 'the survey')}: none of its "
                                     f"{self.data.n_pings} pings has a sounding; nothing to map")
            self.report["survey"] = survey_summary(self.data)
            entry.update(pings=self.data.n_pings, soundings=self.data.n_soundings)
            self.truth = self.data.true_poses
            if self.truth is not None:
                write_tum(self.run_dir / "trajectory_truth.tum", self.data.ping_time_s, self.truth)

    def navigation(self) -> None:
        with self.log.stage("navigation") as entry:
            self.dr = dead_reckon(self.data, self.config.navigation)
            write_tum(self.run_dir / "trajectory_dr.tum", self.data.ping_time_s, self.dr.poses)
            entry.update(mode=self.dr.mode, distance_m=round(float(self.dr.distance_m[-1]), 2))
            if self.truth is not None:
                entry.update(drift_metrics(self.dr.poses, self.truth, self.dr.distance_m))

    def submaps(self) -> None:
        with self.log.stage("submaps") as entry:
            self.world_dr = self.data.world_soundings(self.dr.poses)
            self.keyframes, skipped = build_keyframes(self.data, self.dr.poses, self.dr.distance_m,
                                                      self.config.submaps, self.config.seed,
                                                      world=self.world_dr)
            self.pings = np.array([kf.ping for kf in self.keyframes], dtype=np.int64)
            entry.update(keyframes=len(self.keyframes), skipped_too_few_points=skipped)
            if len(self.keyframes) < 2:
                cfg = self.config.submaps
                entry["no_loops_because"] = (
                    f"{len(self.keyframes)} keyframe(s): {self.dr.distance_m[-1]:.0f} m of track, "
                    f"keyframes every {cfg.keyframe_spacing_m:g} m need {cfg.min_points} soundings "
                    f"each ({skipped} had fewer); the map is the dead-reckoned one")

    def detection(self, pool) -> None:
        """PCSS features once per keyframe, candidates, Gamma; with truth, labels, PR, AP."""
        cfg, d = self.config.pcss, self.d
        with self.log.stage("detection") as entry:
            cache = FeatureCache(cfg, self.run_dir / "cache" / "features")
            t0 = time.perf_counter()
            self.features = features = pool.map(cache, [kf.points for kf in self.keyframes],
                                                progress=self.log.progress("detection", "feature maps"))
            entry["feature_seconds"] = round(time.perf_counter() - t0, 3)
            self.pairs = detect(self.keyframes, features, cfg, self.gate_sigma, d,
                                self.config.submaps.half_window_pings, pool,
                                progress=self.log.progress("detection", "pair"))
            entry.update(pairs_scored=len(self.pairs), loops=int(sum(p.is_loop for p in self.pairs)),
                         pairs_per_keyframe=round(len(self.pairs) / max(len(self.keyframes), 1), 2))
            if self.truth is None or not self.pairs:
                return
            truth_xy = self.truth[self.pings, :2, 3]
            self.true_dist, self.labels = self._truth_labels(self.pairs)
            scores = np.array([p.similarity.gamma for p in self.pairs])
            entry["candidates"] = evaluate(scores, self.labels, cfg.score_threshold)
            rng = np.random.default_rng([self.config.seed, 8])
            self.protocol = proto, proto_labels = balanced_pairs(truth_xy, self.pings, d,
                                                                 cfg.exclude_recent_pings, rng)
            curves = {"detector candidates": (scores, self.labels)}
            if len(proto):
                progress = self.log.progress("detection", "protocol pair")
                s_paper = score_pairs(proto, features, cfg, pool, progress).sum(axis=1)
                positions = np.array([kf.position for kf in self.keyframes])
                s_free = position_free_scores(features, positions, proto, cfg, pool)
                entry["paper_protocol"] = evaluate(s_paper, proto_labels, cfg.score_threshold)
                entry["position_free_protocol"] = evaluate(s_free, proto_labels, cfg.score_threshold)
                curves = {"paper protocol": (s_paper, proto_labels),
                          "position-free protocol": (s_free, proto_labels), **curves}
            plot_pr(curves, self.run_dir / "pr_curve.png",
                    f"PCSS {cfg.pairing}, {cfg.curvature} ({self.config.name})")

    def verification(self, pool) -> None:
        """Register the loops Gamma passed; keep every verdict and its reason."""
        with self.log.stage("verification") as entry:
            self.verifications = self._verify(self.pairs, pool)
            entry.update(self._verification_summary())

    def graph(self, extra_loops: list[Edge] = ()) -> GraphResult:
        """Odometry + accepted loops (+ `extra_loops`, for experiments) -> iSAM2 (+ batch)."""
        with self.log.stage("graph") as entry:
            entry.update(self._solve(extra_loops))
        return self.result

    def refinement(self, pool) -> None:
        """Search for loops again with the keyframes at their optimised poses (pairs not
        scored before), verify the new ones there and solve again; repeat while new loops
        are accepted, at most `graph.refine_rounds` times. On a long survey the DR offset at a
        late revisit outgrows the crops; loops found nearer in time pull it back within reach."""
        cfg = self.config
        with self.log.stage("refinement") as entry:
            entry["rounds"] = rounds = []
            if self.truth is not None:
                entry["keyframe_ate_rmse_m_before"] = self._keyframe_ate()
            for n in range(cfg.graph.refine_rounds):
                C = self._correction()
                seen = {(p.query, p.match) for p in self.pairs}
                new = detect(self.keyframes, self.features, cfg.pcss, self.gate_sigma, self.d,
                             cfg.submaps.half_window_pings, pool,
                             self.log.progress("refinement", f"round {n + 1} pair"), C, seen)
                ver = self._verify(new, pool, C, f"round {n + 1} loop")
                base = len(self.pairs)
                self.pairs = [*self.pairs, *new]
                self.verifications.update({base + k: v for k, v in ver.items()})
                if self.truth is not None:
                    dist, lab = self._truth_labels(new)
                    self.true_dist = np.r_[self.true_dist, dist]
                    self.labels = np.r_[self.labels, lab].astype(np.int8)
                accepted = sum(v.accepted for v in ver.values())
                row = {"round": n + 1, "pairs_scored": len(new),
                       "loops": int(sum(p.is_loop for p in new)), "verified": len(ver),
                       "accepted": int(accepted)}
                if accepted:
                    self.log.stages["graph"].update(self._solve())
                if self.truth is not None:
                    row["keyframe_ate_rmse_m"] = self._keyframe_ate()
                rounds.append(row)
                if not accepted:
                    break
            entry.update(pairs_scored=sum(r["pairs_scored"] for r in rounds),
                         accepted=sum(r["accepted"] for r in rounds))
            if self.protocol is not None and len(self.protocol[0]):
                # the paper's balanced pairs again, with the crops where the last search saw them
                s = score_pairs(self.protocol[0], self.features, cfg.pcss, pool,
                                transform=self._correction())
                entry["paper_protocol_optimised_frame"] = evaluate(
                    s.sum(axis=1), self.protocol[1], cfg.pcss.score_threshold)

    def mapping(self) -> None:
        """Every ping's pose, the soundings again, consistency, PNG, PLY, metrics."""
        with self.log.stage("mapping") as entry:
            self.poses = correct_poses(self.dr.poses, self.dr.distance_m, self.pings,
                                       self.result.poses)
            write_tum(self.run_dir / "trajectory_optimized.tum", self.data.ping_time_s, self.poses)
            self.world_opt = self.data.world_soundings(self.poses)
            entry.update(self._map_outputs())
            if self.truth is not None:
                delta = 10 * self.config.submaps.keyframe_spacing_m
                entry["dr"] = trajectory_metrics(self.dr.poses, self.truth, self.dr.distance_m, delta)
                entry["optimised"] = trajectory_metrics(self.poses, self.truth, self.dr.distance_m,
                                                        delta)

    def visualisation(self) -> None:
        """recording.rrd: maps, trajectories, loop edges and per-loop scores."""
        from bathyslam.viz import write_recording

        with self.log.stage("visualisation") as entry:
            traj = {"dr": self.dr.poses[:, :3, 3], "optimised": self.poses[:, :3, 3]}
            if self.truth is not None:
                traj["truth"] = self.truth[:, :3, 3]
            rrd = write_recording(self.run_dir / "recording.rrd", self.world_dr, self.world_opt,
                                  traj, self.result.poses[:, :3, 3], self._loop_edges(),
                                  self.config.mapping.recording_points, self.config.seed)
            entry.update(path=str(rrd), megabytes=round(rrd.stat().st_size / 2**20, 1))

    # --- helpers ----------------------------------------------------------------------
    def _verify(self, pairs: list, pool, correction: np.ndarray | None = None,
                what: str = "loop") -> dict:
        """verify_loops on `pairs` with the keyframes in the DR frame, or moved by
        `correction` (keyframes, 4, 4) into an optimised one."""
        kf_dr = self.dr.poses[self.pings]

        def crop_of(k: int) -> np.ndarray:
            kf = self.keyframes[k]
            pts = full_crop(self.world_dr, self.data.ping_offsets, kf.ping, kf.pose,
                            self.config.submaps)
            return pts if correction is None else pts @ correction[k, :3, :3].T + correction[k, :3, 3]

        def max_shift(i: int, j: int) -> float:
            return float(self.config.pcss.gate_sigmas * self.gate_sigma(np.array([i]), j)[0])

        poses = kf_dr if correction is None else correction @ kf_dr
        stage = "verification" if correction is None else "refinement"
        return verify_loops(pairs, poses, crop_of, max_shift, self.config.verification, self.d,
                            pool, self.log.progress(stage, what))

    def _correction(self) -> np.ndarray:
        """Per keyframe (keyframes, 4, 4), the rigid motion from its DR pose to its optimised one."""
        return self.result.poses @ np.linalg.inv(self.dr.poses[self.pings])

    def _keyframe_ate(self) -> float:
        """ATE RMSE of the optimised keyframe poses against truth (m)."""
        return ate(self.result.poses, self.truth[self.pings])["ate_rmse_m"]

    def _solve(self, extra_loops: list[Edge] = ()) -> dict:
        """The graph with every loop accepted so far; loops it disowns are marked rejected."""
        kf_dr = self.dr.poses[self.pings]
        self.odometry = odometry_edges(kf_dr, self.pings, self.dr.relative_covariance,
                                       self.config.graph)
        self.accepted = [n for n, v in self.verifications.items() if v.accepted]
        self.loops = [Edge(self.pairs[n].match, self.pairs[n].query, self.verifications[n].T,
                           self.verifications[n].covariance) for n in self.accepted]
        self.result = optimise(kf_dr, self.odometry, [*self.loops, *extra_loops], self.config.graph)
        w, kept = self.result.loop_weights, self.result.kept
        limit = self.config.graph.reject_weight
        for n, weight, k in zip(self.accepted, w, kept):
            if not k:
                self.verifications[n] = replace(
                    self.verifications[n], accepted=False,
                    reason=f"graph: robust weight {weight:.3f} < {limit} (disagrees with the rest)")
        kept_loops = [e for e, k in zip(self.loops, kept) if k]
        write_g2o(self.run_dir / "graph.g2o", self.odometry, kept_loops, self.result.poses)
        return dict(keyframes=len(self.keyframes), odometry_factors=len(self.odometry),
                    loop_factors=len(w), loops_dropped=int(np.sum(~kept)),
                    loops_kept=int(np.sum(kept)), initial_error=self.result.initial_error,
                    final_error=self.result.final_error,
                    loops_down_weighted=int(np.sum(w[kept] < 0.5)),
                    **self._loop_summary([n for n, k in zip(self.accepted, kept) if k]))

    def _truth_labels(self, pairs: list) -> tuple[np.ndarray, np.ndarray]:
        """True keyframe distance and label (1 / 0 / -1 ignored) of each pair."""
        truth_xy = self.truth[self.pings, :2, 3]
        q, m = np.array([[p.query, p.match] for p in pairs], dtype=np.int64).reshape(-1, 2).T
        dist = np.linalg.norm(truth_xy[q] - truth_xy[m], axis=1)
        return dist, pair_labels(dist, self.d)

    def gate_sigma(self, ids: np.ndarray, q: int) -> np.ndarray:
        """DR horizontal sigma of keyframe q relative to each keyframe in `ids`."""
        return self.dr.relative_horizontal_sigma(self.pings[ids], int(self.pings[q]))

    def write_loops(self) -> None:
        """loops.csv with every verdict and, after the graph, each loop's robust weight."""
        weights = {} if self.result is None else dict(zip(self.accepted,
                                                          self.result.loop_weights.tolist()))
        write_loops_csv(self.run_dir / "loops.csv", self.pairs, self.keyframes, self.true_dist,
                        self.labels, self.verifications, self.pose_errors(self.verifications),
                        weights)

    def finish(self, last: int) -> dict:
        """Write report.json (stages, timings, metrics) and return it."""
        self.report["stages"] = self.log.stages
        self.report["skipped_stages"] = [s for s in STAGES[:last + 1] if s not in self.log.stages]
        write_json(self.run_dir / "report.json", self.report)
        return self.report

    def pose_errors(self, verifications: dict) -> dict[int, float]:
        """Translation error of each registered pair's measured relative pose vs truth."""
        if self.truth is None:
            return {}
        out = {}
        for n, v in verifications.items():
            if np.isfinite(v.rmse_m):
                i, j = self.pings[self.pairs[n].match], self.pings[self.pairs[n].query]
                true_T = np.linalg.solve(self.truth[i], self.truth[j])
                out[n] = float(np.linalg.norm(np.linalg.solve(true_T, v.T)[:3, 3]))
        return out

    def _verification_summary(self) -> dict:
        ver = self.verifications
        reasons: dict[str, int] = {}
        for v in ver.values():
            if not v.accepted:
                key = " ".join(v.reason.split(" ")[:2])
                reasons[key] = reasons.get(key, 0) + 1
        accepted = [n for n, v in ver.items() if v.accepted]
        return {"verified": len(ver), "accepted": len(accepted), "rejected": len(ver) - len(accepted),
                "reasons": reasons, **self._loop_summary(accepted),
                "seconds_per_loop": round(float(np.mean([v.seconds for v in ver.values()])), 4)
                if ver else 0.0}

    def _loop_summary(self, accepted: list[int]) -> dict:
        """With truth: how many of these loops are positive / negative and their pose errors."""
        if self.truth is None or not accepted:
            return {}
        e = np.array(list(self.pose_errors({n: self.verifications[n] for n in accepted}).values()))
        lab = self.labels[accepted]
        return {"accepted_positive": int(np.sum(lab == 1)), "accepted_negative": int(np.sum(lab == 0)),
                "accepted_precision": float(np.mean(lab[lab >= 0] == 1)) if np.any(lab >= 0) else None,
                "pose_error_median_m": float(np.median(e)), "pose_error_max_m": float(e.max()),
                "accepted_error_over_0p1d": int(np.sum(e > 0.1 * self.d))}

    def _map_outputs(self) -> dict:
        cfg = self.config.mapping
        cell = cfg.cell_frac * self.d
        lines = survey_lines(self.dr.poses, self.dr.distance_m, cfg, self.d) \
            if self.data.ping_file is None else self.data.ping_file  # line files: one line each
        before = consistency(self.world_dr, lines, self.data.ping_offsets, cell)
        after = consistency(self.world_opt, lines, self.data.ping_offsets, cell)
        plot_maps(self.world_dr, self.world_opt, before, after, self.run_dir / "map_before_after.png",
                  f"{self.config.name}: map before and after loop closure")
        if cfg.write_ply:
            write_map_ply(self.run_dir / "map_before.ply", self.data, self.world_dr, lines)
            write_map_ply(self.run_dir / "map_after.ply", self.data, self.world_opt, lines)
        products = write_products(self.run_dir, self.data, self.world_dr, self.world_opt, lines,
                                  grid_cell_m=cfg.grid_cell_m or cell, laz=cfg.write_laz)
        return {"survey_lines": int(lines.max()) + 1, "cell_m": cell, "products": products,
                "before": before.metrics(), "after": after.metrics()}

    def _loop_edges(self):
        from bathyslam.viz import LoopEdge

        edges = []
        for n, p in enumerate(self.pairs):
            if p.is_loop:
                v = self.verifications.get(n)
                verdict = "loop" if v is None else ("accepted" if v.accepted else "rejected")
                edges.append(LoopEdge(p.query, p.match, verdict, p.similarity.gamma,
                                      v.fitness if v is not None else float("nan")))
        return edges


def run(config: BathySlamConfig, run_dir: Path, visualise: bool = True,
        notify: Notify | None = None, stop_after: str | None = None) -> dict[str, Any]:
    """Run the stages on the configured survey, writing into `run_dir`; `stop_after`
    names the last stage (e.g. "detection" for `loops`). Returns the report."""
    last = STAGES.index(stop_after) if stop_after else len(STAGES) - 1
    r = Run(config, run_dir, notify)
    r.survey()
    r.navigation()
    r.submaps()
    with executor(config.compute) as pool:
        r.detection(pool)
        if last >= STAGES.index("verification") and config.verification.enabled:
            r.verification(pool)
        if last >= STAGES.index("graph"):
            r.graph()
            if config.graph.refine_rounds and config.verification.enabled:
                r.refinement(pool)
    r.write_loops()
    if last < STAGES.index("mapping"):
        return r.finish(last)
    r.mapping()
    if visualise and last >= STAGES.index("visualisation"):
        r.visualisation()
    return r.finish(last)

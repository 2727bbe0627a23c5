"""The run: survey -> DR -> keyframes -> SLAM core -> map -> evaluation -> recording.

`Run` owns the run folder and the report: each stage method is timed into `report.json`
and shown as it runs, and hands what it made to the next as a frozen value (`Prepared`,
`SlamResult`, `Mapped`). The SLAM core (`core.SlamCore`) does detection, verification and
the graph together and never sees truth; with truth, `RunEvaluator` scores its results
afterwards. Outputs go into the run's folder object (`run_folder.RunFolder`), which
stages them and swaps the whole run in at the end, so a failed or killed run leaves the
earlier run intact, and which keeps the SLAM core's window journal for `run --resume`.
"""

from __future__ import annotations

import logging
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace
from functools import partial
from pathlib import Path
from typing import Any, Callable

import numpy as np

from bathyslam.compute import Executor, executor, local_workers, return_freed_memory
from bathyslam.config import BathySlamConfig, dump_config, search_caps
from bathyslam.dataset import Opened, input_fingerprint, open_survey
from bathyslam.core import SlamCore, SlamResult
from bathyslam.errors import BathyslamError, Interrupted
from bathyslam.evaluation.evaluator import LoopTruth, RunEvaluator
from bathyslam.evaluation.loops import plot_pr
from bathyslam.evaluation.stats import EvaluationStats
from bathyslam.geometry import transform
from bathyslam.journal import WindowJournal
from bathyslam.loop_table import write_loops_csv
from bathyslam.loops import LoopRecord, counts, rejection_reasons
from bathyslam.mapping import (Consistency, MapGrids, SoundingFields, consistency, correct_poses,
                               map_grids, placed, plot_maps, survey_lines, write_map_ply)
from bathyslam.navigation import DeadReckoning, dead_reckon
from bathyslam.odometry import Odometry
from bathyslam.pcss.detector import recent_gap_pings
from bathyslam.products import products_entry, vertical_of, write_products
from bathyslam.report import RunReport
from bathyslam.run_folder import PlainFolder, RunFolder
from bathyslam.scales import for_survey
from bathyslam.stage_log import Notify, StageLog
from bathyslam.stats import (DetectionStats, GraphStats, MappingStats, NavigationStats,
                             SubmapStats, SurveyStats, VerificationStats, VisualisationStats)
from bathyslam.submaps import Keyframe, build_keyframes
from bathyslam.summary import survey_summary
from bathyslam.survey import Survey
from bathyslam.track import write_track
from bathyslam.trajectory_io import write_tum

log = logging.getLogger(__name__)

STAGES = ("survey", "navigation", "submaps", "detection", "verification", "graph", "evaluation",
          "mapping", "visualisation")
@dataclass(frozen=True)
class Prepared:
    """The survey, its dead reckoning and its keyframes: what the SLAM core is fed."""

    survey: Survey
    dr: DeadReckoning
    keyframes: list[Keyframe]
    world_dr: np.ndarray  # (N, 3) soundings georeferenced with DR

    @property
    def pings(self) -> np.ndarray:
        return np.array([kf.ping for kf in self.keyframes], dtype=np.int64)


@dataclass(frozen=True)
class Mapped:
    """Every ping's corrected pose, the soundings placed with it, and the consistency of the
    map before and after, on a common grid."""

    poses: np.ndarray  # (P, 4, 4)
    world: np.ndarray  # (N, 3)
    before: Consistency
    after: Consistency
    grids: MapGrids



def _warn_past_gate(loops: list[LoopRecord], cfg: BathySlamConfig) -> None:
    """Loops verified past the navigation gate mean the DR sigma is understated: say so, and
    how far past (the graph keeps them only where it lets the DR stretch that far)."""
    if not loops:
        return
    reach = np.sqrt(2) * cfg.submaps.crop_half_size_m
    sigmas = max((r.distance_m - reach) / ((r.gate_m - reach) / cfg.pcss.place_gate_sigmas)
                 for r in loops)
    kept = sum(r.verdict == "accepted" for r in loops)
    log.warning("%d loops verified past the navigation gate (up to %.1f DR sigmas apart in the "
                "estimate, the gate allows %.1f); the graph kept %d: the navigation's sigma looks "
                "understated (navigation.provided_sigma_frac, or the DR noise settings)",
                len(loops), sigmas, cfg.pcss.gate_sigmas, kept)

def _mappable(opened: Opened) -> Opened:
    """The survey as opened, unless none of its pings has a sounding (one line)."""
    survey = opened.survey
    if survey.n_soundings == 0 and survey.n_pings >= 2:
        raise BathyslamError(f"{survey.meta.get('source', 'the survey')}: none of its "
                             f"{survey.n_pings} pings has a sounding; nothing to map")
    return opened


def _why_no_loops(prep: Prepared, loops: list[LoopRecord], cfg: BathySlamConfig) -> str:
    """One line: why a survey with keyframes closed no loop (too short for the recent window,
    no revisit within the gate, no pair PCSS recognises, or none verified); a `loops` run
    (no verification) asks it only when nothing was proposed."""
    n = counts(loops)
    pings = prep.pings
    gap = recent_gap_pings(cfg.pcss, cfg.submaps.half_window_pings)
    if not loops and pings[-1] - pings[0] < gap:
        return (f"{len(pings)} keyframes over {pings[-1] - pings[0] + 1} pings: too short, a "
                f"keyframe is scored only against those {gap} pings or more before it "
                f"(pcss.exclude_recent_pings, submaps of +-{cfg.submaps.half_window_pings} "
                "pings)")
    if not loops:
        return (f"{len(pings)} keyframes over {prep.dr.distance_m[-1]:.0f} m of track: no revisit "
                "(no earlier keyframe comes back within the navigation gate)")
    proposed = len(loops) - n["no loop"]
    if not proposed:
        best = max(r.similarity.gamma for r in loops)
        return (f"{len(loops)} pairs scored, none above Gamma {cfg.pcss.score_threshold:g} "
                f"(best {best:.2f}): the revisits do not look alike to PCSS")
    reasons = ", ".join(f"{k} {v}" for k, v in rejection_reasons(loops).items())
    return (f"{proposed} loops proposed: {n['rejected']} rejected by verification ({reasons}), "
            f"{n['not verified']} not verified (past verification.max_per_query)")


class Run:
    """One run into one folder: the stages, the report, and (with truth) the evaluator.
    `folder` is an open `RunFolder` (the CLI's runs) or a path written in place."""

    def __init__(self, config: BathySlamConfig, folder: RunFolder | PlainFolder | Path,
                 notify: Notify | None = None):
        if isinstance(folder, (str, Path)):
            folder = PlainFolder(Path(folder), config_text=dump_config(config))
        self.config, self.folder = config, folder
        self.log = StageLog(notify)
        self.report: dict[str, Any] = {"config": config.name, "run_dir": str(folder.final)}
        self.evaluator: RunEvaluator | None = None
        self.evaluated = EvaluationStats()  # what the evaluator found so far

    @property
    def run_dir(self) -> Path:
        """The run's folder (its final place; outputs are written through `folder.path`)."""
        return self.folder.final

    @property
    def d(self) -> float:
        return self.config.submaps.crop_half_size_m

    def prepare(self, opened: Opened | None = None) -> Prepared:
        """Stages survey (`opened` if it was read already), navigation and submaps; the
        config's "auto" scales are set from the survey first (`scales.for_survey`). With
        truth, the evaluator gets it; the stages do not."""
        with self.log.stage("survey") as stage:
            data, truth = _mappable(opened or open_survey(self.config))
            self.config, line = for_survey(self.config, data)
            if line:
                self.log.say(line)
            cfg = self.config
            self.report["survey"] = survey_summary(data, truth,
                                                   threads=local_workers(cfg.compute))
            stage.stats = SurveyStats(pings=data.n_pings, soundings=data.n_soundings)
            if truth is not None:
                write_tum(self.folder.path("trajectory_truth.tum"), data.ping_time_s,
                          truth.poses)
        with self.log.stage("navigation") as stage:
            dr = dead_reckon(data, cfg.navigation)
            write_tum(self.folder.path("trajectory_dr.tum"), data.ping_time_s, dr.poses)
            stage.stats = NavigationStats(
                mode=dr.mode, distance_m=round(float(dr.distance_m[-1]), 2), jumps=len(dr.jumps),
                largest_jump_m=round(float(dr.jump_sizes_m.max(initial=0.0)), 2))
        with self.log.stage("submaps") as stage:
            threads = local_workers(cfg.compute)
            world = data.world_soundings(dr.poses, threads=threads)
            keyframes, skipped = build_keyframes(data, dr.poses, dr.distance_m, cfg.submaps,
                                                 cfg.seed, world=world, breaks=dr.jumps,
                                                 threads=threads)
            why = None if len(keyframes) >= 2 else (
                f"{len(keyframes)} keyframe(s): {dr.distance_m[-1]:.0f} m of track, "
                f"keyframes every {cfg.submaps.keyframe_spacing_m:g} m need "
                f"{cfg.submaps.min_points} soundings each ({skipped} had fewer); the map is "
                f"the dead-reckoned one")
            stage.stats = SubmapStats(keyframes=len(keyframes), skipped_too_few_points=skipped,
                                      no_loops_because=why)
        prep = Prepared(survey=data, dr=dr, keyframes=keyframes, world_dr=world)
        if truth is not None:
            self.evaluator = RunEvaluator(cfg, truth.poses, prep.pings)
            self.evaluated = replace(self.evaluated,
                                     navigation=self.evaluator.drift(dr.poses, dr.distance_m))
        return prep

    def slam(self, prep: Prepared, pool: Executor, *, close_loops: bool = True,
             detector=None) -> SlamResult:
        """The SLAM core over the keyframes; `detector` replaces PCSS (the benchmark's
        baselines). Stages detection, verification and graph; graph.g2o."""
        cfg = self.config

        def crop_of(k: int) -> np.ndarray:  # in the keyframe's DR body frame
            kf = prep.keyframes[k]
            return transform(np.linalg.inv(kf.pose), prep.world_dr[kf.crop_rows])

        journal = None if self.folder.state is None else WindowJournal(
            self.folder.state / ("loops" if close_loops else "proposals"))  # `run` or `loops`
        odometry = Odometry.from_dead_reckoning(prep.dr, prep.pings, cfg,
                                                ping_time_s=prep.survey.ping_time_s,
                                                fixes=prep.survey.fixes)
        core = SlamCore.from_config(cfg, odometry=odometry,
                                    crop_of=crop_of, close_loops=close_loops,
                                    cache_folder=self.folder.cache / "features",
                                    detector=detector, journal=journal)
        self.log.running("detection")
        result = core.run(prep.keyframes, pool, progress=self.log.progress("slam", "keyframe"),
                          feature_progress=self.log.progress("detection", "feature maps"))
        s, loops, n_kf = result.seconds, result.loops, len(prep.keyframes)
        top_k, per_query = search_caps(cfg)
        self.log.record("detection", s.features + s.search,
                        DetectionStats.of(result, keyframes=n_kf, retrieval_top_k=top_k))
        n = counts(loops)
        closed = n["accepted"] + n["dropped"] if core.verifier is not None else 0
        if n_kf >= 2 and closed == 0 and (core.verifier is not None or n["no loop"] == len(loops)):
            self.report["no_loops_because"] = _why_no_loops(prep, loops, cfg)
        if core.verifier is None:
            return result  # loops proposed, not closed: the graph is the DR chain
        self.log.record("verification", s.verification,
                        VerificationStats.of(result, max_per_query=per_query))
        _warn_past_gate([r for r in loops if r.past_gate and r.is_factor], cfg)
        self.log.record("graph", s.graph, GraphStats.of(result))
        core.graph.write_g2o(self.folder.path("graph.g2o"), result.graph)
        return result

    @staticmethod
    def corrected(prep: Prepared, result: SlamResult) -> np.ndarray:
        """Every ping's pose (P, 4, 4) after loop closure: the keyframes' optimised poses,
        interpolated along the track."""
        return correct_poses(prep.dr.poses, prep.dr.distance_m, prep.pings, result.graph.poses)

    def mapping(self, prep: Prepared, poses: np.ndarray, *,
                alongside: Callable[[Mapped], None] | None = None) -> Mapped:
        """The soundings placed with every ping's pose (`corrected`), consistency, PNG, PLY,
        GeoTIFF, LAZ, TUM. Each map's files are written on a side thread (numpy, GDAL, LAZ
        compression and file writes release the GIL) while this one makes the consistency of
        both maps and the grids, one map after the other (the stage's largest temporaries),
        and then runs `alongside(mapped)` (the recording) before waiting for the files. The
        stage's seconds are its own: the time to the grids and the wait for the files after
        `alongside`, not the time they ran beside it."""
        cfg, data, dr = self.config.mapping, prep.survey, prep.dr
        with ThreadPoolExecutor(2) as side:
            self.log.start("mapping")
            start = time.perf_counter()
            cell = cfg.cell_frac * self.d  # the consistency grid's
            lines = survey_lines(dr.poses, dr.distance_m, cfg, self.d) \
                if data.ping_file is None else data.ping_file  # line files: one line each
            fields = SoundingFields.of(data, lines)  # once for both maps: 0.3 GiB at 100 %
            files = [side.submit(self._write_map, "before", data, prep.world_dr, dr.poses,
                                 fields)]
            write_tum(self.folder.path("trajectory_optimized.tum"), data.ping_time_s, poses)
            files.append(side.submit(write_track, self.folder.path, data, dr.poses, poses,
                                     lines))
            world = data.world_soundings(poses, threads=local_workers(self.config.compute))
            files.append(side.submit(self._write_map, "after", data, world, poses, fields,
                                     laz=cfg.write_laz))
            before = consistency(prep.world_dr, lines, data.ping_offsets, cell)
            after = consistency(world, lines, data.ping_offsets, cell)
            grids = map_grids(prep.world_dr, world, before, after)
            plot_maps(grids, before, after, self.folder.path("map_before_after.png"),
                      title=f"{self.config.name}: map before and after loop closure")
            seconds = time.perf_counter() - start
            mapped = Mapped(poses=poses, world=world, before=before, after=after, grids=grids)
            if alongside is not None:
                alongside(mapped)
            start = time.perf_counter()
            written = [name for f in files for name in f.result()]
            seconds += time.perf_counter() - start
            self.log.record("mapping", seconds, MappingStats(
                survey_lines=int(lines.max()) + 1, cell_m=cell, before=before, after=after,
                products=products_entry(data, cfg.grid_cell_m, vertical_of(data, cfg.vertical),
                                        written)))
        return mapped

    def _write_map(self, name: str, data: Survey, world: np.ndarray, poses: np.ndarray,
                   fields: SoundingFields, *, laz: bool = False) -> list[str]:
        """One map's map_<name>.ply (with `write_ply`), GeoTIFF and (with `laz`) LAZ; the PLY
        and the LAZ hold the withheld soundings too, placed with `poses`."""
        cfg = self.config.mapping
        points = placed(data, world, poses)
        if cfg.write_ply:
            write_map_ply(self.folder.path(f"map_{name}.ply"), data, points, fields)
        return write_products(self.folder.path, data, name, points, fields,
                              grid_cell_m=cfg.grid_cell_m, vertical=vertical_of(data, cfg.vertical),
                              laz=laz, bag=laz and cfg.write_bag)

    def evaluation(self, prep: Prepared, result: SlamResult, pool: Executor,
                   poses: np.ndarray | None = None) -> LoopTruth | None:
        """With truth: the loops, the paper's protocol (pr_curve.png) and, given every
        ping's corrected pose, the trajectories, into `evaluated`; None without truth."""
        ev = self.evaluator
        if ev is None:
            return None
        with self.log.stage("evaluation"):
            truth = ev.loop_truth(result.loops)
            positions = np.array([kf.position for kf in prep.keyframes]).reshape(-1, 3)
            protocol, curves = ev.protocol(result.features, positions, pool,
                                           self.log.progress("evaluation", "protocol pair"))
            paper, free = protocol or (None, None)
            self.evaluated = replace(self.evaluated, loops=ev.loops(result.loops, truth),
                                     paper_protocol=paper, position_free_protocol=free)
            if result.loops:
                scores = np.array([r.similarity.gamma for r in result.loops])
                curves["detector candidates"] = (scores, truth.labels)
                cfg = self.config.pcss
                plot_pr(curves, self.folder.path("pr_curve.png"),
                        f"PCSS {cfg.pairing}, {cfg.curvature} ({self.config.name})")
            if poses is not None:
                self.evaluated = ev.trajectories(self.evaluated, prep.dr.poses, poses,
                                                 prep.dr.distance_m, result.graph.poses)
        return truth

    def visualisation(self, prep: Prepared, result: SlamResult, mapped: Mapped) -> None:
        """recording.rrd: the maps before and after, the top-down grids, the SLAM replayed,
        the loops (viz.py)."""
        from bathyslam.viz import Scene, write_recording

        data = prep.survey
        with self.log.stage("visualisation") as stage:
            traj = {"dr": prep.dr.poses[:, :3, 3], "optimised": mapped.poses[:, :3, 3]}
            if self.evaluator is not None:
                traj["truth"] = self.evaluator.truth[:, :3, 3]
            scene = Scene(before=prep.world_dr, after=mapped.world, ping_offsets=data.ping_offsets,
                          ping_time_s=data.ping_time_s, trajectories=traj,
                          keyframe_pings=prep.pings, keyframe_dr=prep.dr.poses[prep.pings],
                          keyframe_final=result.graph.poses,
                          keyframe_crops=[kf.points for kf in prep.keyframes],
                          estimates=result.estimates, loops=[r for r in result.loops if r.is_loop],
                          grids=mapped.grids, crs=data.meta.get("crs"),
                          survey_origin_m=tuple(data.meta.get("origin_m", (0.0, 0.0))))
            rrd = write_recording(self.folder.path("recording.rrd"), scene,
                                  max_points=self.config.mapping.recording_points,
                                  seed=self.config.seed)
            stage.stats = VisualisationStats(path=str(self.run_dir / "recording.rrd"),
                                             megabytes=round(rrd.stat().st_size / 2**20, 1))

    def as_json(self, last: int = len(STAGES) - 1) -> dict[str, Any]:
        """report.json as it stands, built here from the stages' and the evaluation's
        statistics; `last`: the index in STAGES of the last stage asked for."""
        evaluation = {} if self.evaluated.empty else {"evaluation": self.evaluated.entry()}
        return {**self.report, **evaluation, "stages": self.log.as_json(),
                "skipped_stages": [s for s in STAGES[:last + 1] if s not in self.log.stages]}

    def summary(self) -> RunReport:
        """The report so far, typed."""
        return RunReport.from_dict(self.as_json())

    def finish(self, result: SlamResult, truth: LoopTruth | None, last: int) -> dict:
        """loops.csv and report.json (stages, timings, metrics), and the folder committed;
        returns the report."""
        write_loops_csv(self.folder.path("loops.csv"), result.loops, truth)
        report = self.as_json(last)
        self.folder.commit(report)
        return report


def run(config: BathySlamConfig, run_dir: Path, visualise: bool = True,
        notify: Notify | None = None, stop_after: str | None = None,
        resume: bool = False) -> dict[str, Any]:
    """Run the stages on the configured survey into the run folder `run_dir`; `stop_after`
    "detection" proposes loops without closing them or mapping (the `loops` command);
    `resume` continues the unfinished run there. Returns the report; raises `Interrupted`
    on SIGINT, with what was finished."""
    last = STAGES.index(stop_after) if stop_after else len(STAGES) - 1
    close = last >= STAGES.index("graph")
    opened = _mappable(open_survey(config))  # first: config.yaml holds the scales in effect
    config, line = for_survey(config, opened.survey)
    with RunFolder(Path(run_dir), config_text=dump_config(config), resume=resume,
                   inputs=input_fingerprint(config)) as folder:
        r = Run(config, folder, notify)
        if line:
            r.log.say(line)
        try:
            prep = r.prepare(opened)
            with executor(config.compute) as pool:
                result = r.slam(prep, pool, close_loops=close)
                poses = r.corrected(prep, result) if close else None
                truth = r.evaluation(prep, result, pool, poses)
            # nothing after the evaluation reads the feature maps (1.2 GB at Antarctica
            # scale), and the workers are gone: freed, the maps' memory goes back to the OS
            # before the map is made (glibc would keep it resident, unused)
            result = replace(result, features=[])
            return_freed_memory()
            if close:
                r.mapping(prep, poses, alongside=partial(r.visualisation, prep, result)
                          if visualise else None)
            r.log.running("writing the report")
            return r.finish(result, truth, last)
        except KeyboardInterrupt:
            raise Interrupted(stage=r.log.current, finished=r.log.finished()) from None

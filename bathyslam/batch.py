"""The batch solve after iSAM2 (docs/design.md, Pose graph): what iSAM2 carries as noise on
every odometry edge, estimated as what it is, then the loops and fixes the solution disowns
dropped.

In order: with fixes, one solve with them Gaussian (pulled in before any kernel judges them);
the heading error's model by the evidence (`heading.choose`), the survey's calibration at it
(`calibration.estimate`), the heading model again at that calibration; the configured solver
(LM, or GNC with every factor but the loops and fixes a known inlier); the robust weights, the
lone loops (`graph.lone_loops`), and one more solve without what falls below
`reject_weight`. Every solve of the search builds a factor graph; the parts that do not change
between them (the prior and the depth factors, the heading factors of a white noise, the
odometry and loops at no calibration) are built once (`BatchGraphs`): building them in Python
was three quarters of the batch solve's time.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bathyslam.absolute import Absolute, Fix, StartPrior
from bathyslam.calibration import (Calibration, CalibrationFit, CalibrationPrior, corrected_loop,
                                   loop_distortion)
from bathyslam.calibration import estimate as calibrate
from bathyslam.config import GraphConfig
from bathyslam.heading import (HeadingFit, HeadingModel, HeadingTrack, choose, heading_chain,
                               heading_measurements, heading_values)


@dataclass(frozen=True)
class BatchModel:
    """What the batch solve carries as variables of its own instead of as noise on every
    odometry edge, as iSAM2 has them: the survey's calibration (`calibration`) and the heading
    error (`heading`); with them, the odometry's covariances that leave them out."""

    covariances: tuple[np.ndarray, ...]  # one per odometry edge, in order
    directions: np.ndarray  # (K, 2) the DR track's direction at each keyframe
    distances_m: np.ndarray  # (K,) DR distance travelled to each keyframe
    calibration: CalibrationPrior | None  # None: not estimated
    heading: HeadingModel | None  # its stated sigmas, where the choice starts; None: no states
    track: HeadingTrack | None  # the DR headings the states explain
    deviation_rad: float = 0.0  # prior sigma of a compass deviation, when tried


@dataclass(frozen=True)
class BatchOutcome:
    """The batch solve's solution and verdicts."""

    values: object  # gtsam Values: poses and heading states
    graph: object  # the last factor graph solved
    loop_weights: np.ndarray  # (L,)
    kept: np.ndarray  # (L,) loops kept
    lone: np.ndarray  # (L,)
    fix_weights: np.ndarray  # (F,)
    kept_fixes: np.ndarray  # (F,)
    heading: HeadingFit | None
    calibration: CalibrationFit | None


class BatchGraphs:
    """Factor graphs of the batch solve for any calibration, heading model and subset of loops
    and fixes, from parts built once."""

    def __init__(self, cfg: GraphConfig, *, initial: np.ndarray, odometry: list,
                 loops: list, fixes: list[Fix], absolute: Absolute, start: StartPrior,
                 batch: BatchModel | None) -> None:
        import gtsam

        from bathyslam.graph import clean_pose, noise_model

        self.cfg, self.initial, self.batch = cfg, initial, batch
        self.odometry, self.loops, self.fixes = odometry, loops, fixes
        self.absolute, self.start = absolute, start
        covariances = batch.covariances if batch is not None else [e.covariance for e in odometry]
        self._odometry_rot = [clean_pose(e.T).rotation() for e in odometry]
        self._odometry_noise = [noise_model(c, None) for c in covariances]
        self._loop_rot = [clean_pose(e.T).rotation() for e in loops]
        self._loop_noise = {robust: [noise_model(e.covariance, cfg if robust else None)
                                     for e in loops]
                            for robust in (True, False)}
        self._odometry_t = np.array([e.T[:3, 3] for e in odometry]).reshape(-1, 3)
        self._loop_T = np.array([e.T for e in loops]).reshape(-1, 4, 4)
        if batch is not None:
            d, u = batch.distances_m, batch.directions
            i = np.array([e.i for e in loops], dtype=np.int64)
            j = np.array([e.j for e in loops], dtype=np.int64)
            self._odometry_at = np.array([0.5 * (d[e.i] + d[e.j]) for e in odometry])
            self._loop_R = initial[i, :3, :3]
            self._loop_at = np.column_stack([d[i], d[j]])
            levers = [loop_distortion(e.T, initial[e.i, :3, :3], u[e.i], u[e.j]) for e in loops]
            self._loop_levers = (np.array([b[0] for b in levers]).reshape(-1, 2),
                                 np.array([b[1] for b in levers]).reshape(-1, 2))
        self._parts: dict = {}
        self._gtsam = gtsam

    def _part(self, key, build):
        """A cached NonlinearFactorGraph of the factors `build()` gives."""
        if key not in self._parts:
            graph = self._gtsam.NonlinearFactorGraph()
            for factor in build():
                graph.add(factor)
            self._parts[key] = graph
        return self._parts[key]

    def graph(self, *, loops: np.ndarray | None = None, fixes: np.ndarray | None = None,
              robust: bool = True, robust_fixes: bool = True, cal: Calibration | None = None,
              heading: HeadingModel | None = None):
        """The prior, the absolute factors, the odometry (at `cal`), the heading states of
        `heading`, the fixes kept by the mask `fixes` and the loops kept by `loops` (under the
        kernel if `robust`; their crops' distortion under `cal` taken out), in that order:
        the loops come last, the fixes before them."""
        gtsam = self._gtsam
        keep_fix = np.ones(len(self.fixes), bool) if fixes is None else fixes
        keep_loop = np.ones(len(self.loops), bool) if loops is None else loops
        free_yaw, free_position = heading is not None, bool(keep_fix.any())
        graph = gtsam.NonlinearFactorGraph()
        graph.push_back(self._part(("fixed", free_yaw, free_position), lambda: [
            self.start.factor(self.initial[0], free_yaw=free_yaw, free_position=free_position),
            *(f for k, pose in enumerate(self.initial) for f in self.absolute.factors(k, pose))]))
        if cal is None:
            graph.push_back(self._part("odometry", lambda: self._odometry_factors(None)))
        else:
            for factor in self._odometry_factors(cal):
                graph.add(factor)
        if heading is not None:
            track = self.batch.track
            graph.push_back(self._part(("measured", heading.white_rad, heading.deviation_rad > 0),
                                       lambda: heading_measurements(heading, track, self.initial)))
            graph.push_back(self._part(("chain", heading), lambda: heading_chain(heading, track)))
        for f, k in zip(self.fixes, keep_fix):
            if k:
                graph.add(f.factor(self.cfg.kernel_width if robust_fixes else None))
        if cal is None and keep_loop.all():
            graph.push_back(self._part(("loops", robust), lambda: self._loop_factors(None, robust)))
        else:
            for factor, k in zip(self._loop_factors(cal, robust), keep_loop):
                if k:
                    graph.add(factor)
        return graph

    def odometry_edges(self, cal: Calibration | None) -> list:
        """The odometry edges as the batch solve takes them: with a `BatchModel`, their
        covariances without the terms it carries and, with `cal`, their translations as the
        calibrated DVL would have measured them; else as iSAM2 has them."""
        from bathyslam.graph import Edge

        if self.batch is None:
            return list(self.odometry)
        t = (self._odometry_t if cal is None
             else cal.true_translation(self._odometry_t, self._odometry_at))
        out = []
        for e, cov, t_e in zip(self.odometry, self.batch.covariances, t, strict=True):
            T = e.T.copy()
            T[:3, 3] = t_e
            out.append(Edge(e.i, e.j, T, cov))
        return out

    def loop_edges(self, cal: Calibration | None) -> list:
        """The loops with their crops' distortion under `cal` taken out (`calibration`)."""
        from bathyslam.graph import Edge

        if cal is None or self.batch is None:
            return list(self.loops)
        T = corrected_loop(self._loop_T, self._loop_R, self._loop_levers, cal, self._loop_at)
        return [Edge(e.i, e.j, T_e, e.covariance) for e, T_e in zip(self.loops, T)]

    def _odometry_factors(self, cal: Calibration | None) -> list:
        return [self._between(e, rot, noise) for e, rot, noise in
                zip(self.odometry_edges(cal), self._odometry_rot, self._odometry_noise)]

    def _loop_factors(self, cal: Calibration | None, robust: bool) -> list:
        return [self._between(e, rot, noise) for e, rot, noise in
                zip(self.loop_edges(cal), self._loop_rot, self._loop_noise[robust])]

    def _between(self, edge, rot, noise):
        """BetweenFactorPose3 of an edge whose rotation, cleaned once, is `rot`."""
        from gtsam.symbol_shorthand import X

        gtsam = self._gtsam
        return gtsam.BetweenFactorPose3(X(edge.i), X(edge.j),
                                        gtsam.Pose3(rot, np.asarray(edge.T[:3, 3], dtype=float)),
                                        noise)


def solve_batch(parts: BatchGraphs, online, *, support_keyframes: int) -> BatchOutcome:
    """The batch solve from iSAM2's estimate `online` (module docstring)."""
    from bathyslam.graph import lm, lone_loops, robust_weight

    cfg, batch, n = parts.cfg, parts.batch, len(parts.initial)
    estimate, cal, cal_fit, fit = online, None, None, None
    if cfg.batch == "none":
        graph = parts.graph()
    else:
        if parts.fixes:  # pulled in to the fixes before any kernel judges them
            estimate = lm(parts.graph(robust_fixes=False), estimate)
        if batch is not None and batch.heading is not None:
            fit, estimate = _fit_heading(parts, None, estimate, batch.heading)
        if batch is not None and batch.calibration is not None:
            model = None if fit is None else fit.model

            def build(c: Calibration):
                return parts.graph(cal=c, heading=model)

            start = estimate if model is None else heading_values(model, n, estimate)
            cal_fit, estimate = calibrate(build, start, batch.calibration, lm)
            cal = cal_fit.calibration
            if fit is not None:  # the model again at the calibration found, from the last
                fit, estimate = _fit_heading(parts, cal, estimate, fit.model)
        model = None if fit is None else fit.model
        graph = parts.graph(cal=cal, heading=model)
        if cfg.batch == "gnc":
            estimate = _gnc(parts, estimate, cal=cal, heading=model)
        else:
            estimate = lm(graph, estimate)
    model = None if fit is None else fit.model
    weights = np.array([robust_weight(f, estimate) for f in parts._loop_factors(cal, True)])
    fix_weights = np.array([robust_weight(f.factor(cfg.kernel_width), estimate)
                            for f in parts.fixes])
    kept, kept_fixes = weights >= cfg.reject_weight, fix_weights >= cfg.reject_weight
    lone = lone_loops(parts.loops, kept, support_keyframes)
    kept &= ~lone
    if not (kept.all() and kept_fixes.all()):  # drop what the solution disowns, solve again
        graph = parts.graph(loops=kept, fixes=kept_fixes, cal=cal, heading=model)
        estimate = lm(graph, estimate)
        weights = np.where(kept,
                           [robust_weight(f, estimate) for f in parts._loop_factors(cal, True)],
                           weights)
        fix_weights = np.where(kept_fixes, [robust_weight(f.factor(cfg.kernel_width), estimate)
                                            for f in parts.fixes], fix_weights)
    if fit is not None:
        fit = fit.at(estimate, batch.track)
    return BatchOutcome(values=estimate, graph=graph, loop_weights=weights, kept=kept, lone=lone,
                        fix_weights=fix_weights, kept_fixes=kept_fixes, heading=fit,
                        calibration=cal_fit)


def _fit_heading(parts: BatchGraphs, cal: Calibration | None, start, base: HeadingModel):
    """`heading.choose` from `base` on the graph at `cal`, each model solved by LM from
    `start` or from the solution of the model it steps from."""
    from bathyslam.graph import lm

    n = len(parts.initial)

    def solve(model: HeadingModel, near):
        graph = parts.graph(cal=cal, heading=model)
        return graph, lm(graph, heading_values(model, n, start if near is None else near))

    fit, _, values = choose(base, parts.batch.track, solve, mode=parts.cfg.heading_model,
                            deviation_rad=parts.batch.deviation_rad)
    return fit, values


def _gnc(parts: BatchGraphs, start, *, cal, heading):
    """Graduated non-convexity over Gaussian loops and fixes; every other factor is a known
    inlier."""
    import gtsam

    graph = parts.graph(robust=False, robust_fixes=False, cal=cal, heading=heading)
    params = gtsam.GncLMParams()
    params.setKnownInliers(list(range(graph.size() - len(parts.loops) - len(parts.fixes))))
    return gtsam.GncLMOptimizer(graph, start, params).optimize()

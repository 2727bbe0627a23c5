"""The pose graph (docs/design.md, Pose graph): keyframe poses in gtsam, solved by iSAM2.

A prior on the first keyframe, BetweenFactorPose3 odometry with the DR relative covariance,
what the survey measures absolutely (`absolute`: depth, and optionally tilt, on every
keyframe; position fixes), and BetweenFactorPose3 loop factors under a robust kernel (Cauchy
by default). `PoseGraph` grows in survey order and iSAM2 gets only the new factors at each
update, as an online system's would (the SLAM core searches the next keyframes in that
estimate). The batch solve (Levenberg-Marquardt, or GNC) then carries what iSAM2 has as noise
on every edge as variables of its own (`BatchModel`): the heading error as states with the
model the evidence chooses (`heading`), and the DVL's scale error and misalignment, one each
for the survey (`calibration`). Loops whose robust weight at the solution falls below
`reject_weight` (they disagree with the odometry and the other loops) are dropped, and so are
fixes, and the graph is solved once more. Covariances are in gtsam's Pose3 tangent order
[rot, trans].
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from bathyslam.absolute import NO_ABSOLUTE, Absolute, Fix, StartPrior
from bathyslam.batch import BatchGraphs, BatchModel, solve_batch
from bathyslam.calibration import CalibrationFit
from bathyslam.config import GraphConfig
from bathyslam.errors import BathyslamError
from bathyslam.heading import HeadingFit, heading_values
from bathyslam.outputs import atomic_path


LOOP_ITERATIONS = 20  # most extra iSAM2 iterations after an update that added loops
SETTLED_M = 0.01  # ... stopping once no keyframe moves more than this


@dataclass(frozen=True)
class Edge:
    """A relative-pose measurement T_i^-1 T_j between keyframes i < j, covariance in frame j."""

    i: int
    j: int
    T: np.ndarray  # (4, 4)
    covariance: np.ndarray  # (6, 6) [rot, trans]


@dataclass(frozen=True, kw_only=True)
class GraphResult:
    """Optimised keyframe poses and how the solve went."""

    poses: np.ndarray  # (K, 4, 4) T_world_vehicle
    online_poses: np.ndarray  # (K, 4, 4) iSAM2's estimate before the batch solve
    initial_error: float  # graph error at the DR poses
    final_error: float
    loop_weights: np.ndarray  # (L,) robust weight of each loop at the solution (1 = trusted)
    kept: np.ndarray  # (L,) False for loops dropped for a weight below `reject_weight`, or lone
    lone: np.ndarray  # (L,) dropped because no other kept loop confirms them (`lone_loops`)
    heading: HeadingFit | None = None  # the heading model kept and its states (None: off)
    calibration: CalibrationFit | None = None  # the survey's (None: not estimated)
    fixes: tuple["FixOutcome", ...] = ()  # per fix, in order


@dataclass(frozen=True)
class FixOutcome:
    """A fix's distance from the track before (DR) and after the solve, and its weight."""

    fix: Fix
    before_m: float
    after_m: float
    weight: float
    kept: bool

    def summary(self) -> dict:
        return {"t_s": self.fix.t_s, "keyframe": self.fix.k, "sigma_m": self.fix.sigma_m,
                "residual_dr_m": self.before_m, "residual_m": self.after_m,
                "weight": self.weight, "kept": self.kept}


def clean_pose(T: np.ndarray):
    """gtsam Pose3 from a 4x4 matrix, rotation re-orthonormalised (Pose3 does not)."""
    import gtsam

    U, _, Vt = np.linalg.svd(T[:3, :3])
    R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    return gtsam.Pose3(gtsam.Rot3(R), np.asarray(T[:3, 3], dtype=float))


def odometry_edges(poses: np.ndarray, pings: np.ndarray, relative_covariance,
                   cfg: GraphConfig) -> list[Edge]:
    """DR relative poses between consecutive keyframes, covariances floored so that the
    rotation and translation sigmas never drop below `odometry_sigma_floor_*`."""
    floor = np.diag([np.radians(cfg.odometry_sigma_floor_deg) ** 2] * 3
                    + [cfg.odometry_sigma_floor_m**2] * 3)
    edges = []
    for k in range(1, len(pings)):
        T = np.linalg.solve(poses[k - 1], poses[k])
        edges.append(Edge(k - 1, k, T,
                          relative_covariance(int(pings[k - 1]), int(pings[k])) + floor))
    return edges


def noise_model(cov: np.ndarray, cfg: GraphConfig | None):
    """Gaussian model of `cov`, wrapped in the configured robust kernel when cfg is given."""
    import gtsam

    base = gtsam.noiseModel.Gaussian.Covariance(np.asarray(cov, dtype=float))
    if cfg is None or cfg.robust_kernel == "none":
        return base
    estimator = {"cauchy": gtsam.noiseModel.mEstimator.Cauchy,
                 "huber": gtsam.noiseModel.mEstimator.Huber}[cfg.robust_kernel]
    return gtsam.noiseModel.Robust.Create(estimator.Create(cfg.kernel_width), base)


def _factor(edge: Edge, robust: GraphConfig | None):
    import gtsam
    from gtsam.symbol_shorthand import X

    return gtsam.BetweenFactorPose3(X(edge.i), X(edge.j), clean_pose(edge.T),
                                    noise_model(edge.covariance, robust))


def lm(graph, start):
    """gtsam's Levenberg-Marquardt from `start`, default parameters."""
    import gtsam

    return gtsam.LevenbergMarquardtOptimizer(graph, start,
                                             gtsam.LevenbergMarquardtParams()).optimize()


def _poses(values, n: int) -> np.ndarray:
    """The n keyframe poses (n, 4, 4) of `values` (keys X(0)..X(n-1), in key order)."""
    import gtsam

    flat = gtsam.utilities.extractPose3(values)  # (n, 12): rotation row by row, translation
    if len(flat) != n:
        raise ValueError(f"{len(flat)} poses in the values, expected {n}")
    out = np.tile(np.eye(4), (n, 1, 1))
    out[:, :3, :3] = flat[:, :9].reshape(-1, 3, 3)
    out[:, :3, 3] = flat[:, 9:]
    return out


class PoseGraph:
    """The keyframe graph as it grows: `add_keyframe` / `add_loop` queue factors, `update`
    hands only the new ones to iSAM2 (VisualISAM2Example style), `estimate` reads the
    current solution, `solve` polishes it and disowns loops, `write_g2o` writes it."""

    def __init__(self, cfg: GraphConfig, *, support_keyframes: int = 0,
                 absolute: Absolute = NO_ABSOLUTE, batch: BatchModel | None = None,
                 start: StartPrior | None = None, fixes: tuple[Fix, ...] = ()) -> None:
        import gtsam

        self.cfg, self.support_keyframes, self.absolute = cfg, support_keyframes, absolute
        self.batch, self.fixes = batch, tuple(fixes)
        tight = np.radians(cfg.prior_sigma_deg)
        self.start = start or StartPrior(tilt_rad=tight, yaw_rad=tight,
                                         position_m=cfg.prior_sigma_m)
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(cfg.relinearize_threshold)
        params.relinearizeSkip = 1
        # Cholesky met "indeterminate system" on DR chains; QR did not
        params.setFactorization("QR")
        self._isam = gtsam.ISAM2(params)
        self._new, self._values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        self.initial: list[np.ndarray] = []  # DR pose of each keyframe
        self.odometry: list[Edge] = []
        self.loops: list[Edge] = []
        self._estimate = np.zeros((0, 4, 4))
        self._new_loops = False

    @classmethod
    def from_config(cls, cfg: GraphConfig, *, support_keyframes: int,
                    absolute: Absolute = NO_ABSOLUTE, batch: BatchModel | None = None,
                    start: StartPrior | None = None, fixes: tuple[Fix, ...] = ()) -> "PoseGraph":
        """`support_keyframes`: how far (in keyframes) a loop's ends may be from another
        loop's for it to confirm this one, with `lone_loops: drop` (0: never dropped);
        `absolute`: the DR's tilt and depth sigmas, each kept only if `cfg` asks for it;
        `batch`: what the batch solve estimates, kept where `cfg` asks for it; `start`: the
        prior on keyframe 0 (None: tight, at its DR pose); `fixes`: absolute positions."""
        absolute = Absolute(tilt_rad=absolute.tilt_rad if cfg.tilt_factor else None,
                            depth_m=absolute.depth_m if cfg.depth_factor else None)
        if batch is not None:
            batch = replace(batch, calibration=batch.calibration if cfg.calibration else None,
                            heading=batch.heading if cfg.heading_model != "none" else None)
        return cls(cfg, support_keyframes=support_keyframes if cfg.lone_loops == "drop" else 0,
                   absolute=absolute, batch=batch if cfg.batch != "none" else None, start=start,
                   fixes=fixes)

    def __len__(self) -> int:
        return len(self.initial)

    def add_keyframe(self, dr_pose: np.ndarray, odometry: Edge | None = None) -> int:
        """Keyframe k (the next id) at its DR pose: its depth (and tilt) factors, a prior
        for the first, else the odometry edge from k - 1, with the guess k - 1's current
        estimate composed with it."""
        from gtsam.symbol_shorthand import X

        k = len(self.initial)
        if k == 0:
            self._new.add(self.start.factor(dr_pose))
            guess = clean_pose(dr_pose)
        else:
            if odometry is None or (odometry.i, odometry.j) != (k - 1, k):
                raise ValueError(f"keyframe {k} needs the odometry edge ({k - 1}, {k})")
            self.odometry.append(odometry)
            self._new.add(_factor(odometry, None))
            last = (self._values.atPose3(X(k - 1)) if self._values.exists(X(k - 1))
                    else clean_pose(self._estimate[k - 1]))
            guess = last.compose(clean_pose(odometry.T))
        for factor in self.absolute.factors(k, dr_pose):
            self._new.add(factor)
        self._values.insert(X(k), guess)
        self.initial.append(np.asarray(dr_pose, dtype=float))
        return k

    def add_loop(self, edge: Edge) -> None:
        """A loop factor (robust kernel) between two keyframes already added."""
        if not 0 <= edge.i < edge.j < len(self.initial):
            raise ValueError(f"loop ({edge.i}, {edge.j}) between keyframes not in the graph")
        self.loops.append(edge)
        self._new.add(_factor(edge, self.cfg))
        self._new_loops = True

    def update(self) -> None:
        """iSAM2 with the factors and keyframes added since the last update (more iterations
        after loops, which can move the solution far)."""
        import gtsam

        if self._new.size() == 0 and self._values.size() == 0:
            return
        n = len(self.initial)
        try:
            self._isam.update(self._new, self._values)
            self._estimate = _poses(self._isam.calculateEstimate(), n)
            for _ in range(LOOP_ITERATIONS if self._new_loops else 0):
                # a loop that closes a large drift starts far out in its robust kernel, whose
                # weight then is tiny: iterate (iSAM2 relinearises) until the poses settle
                self._isam.update()
                before, self._estimate = self._estimate, _poses(self._isam.calculateEstimate(), n)
                if np.abs(self._estimate[:, :3, 3] - before[:, :3, 3]).max() < SETTLED_M:
                    break
        except RuntimeError as err:
            raise _graph_error(err) from None
        self._new, self._values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        self._new_loops = False

    def estimate(self) -> np.ndarray:
        """The keyframe poses (K, 4, 4) at the last update."""
        return self._estimate

    def solve(self) -> GraphResult:
        """The batch solve from iSAM2's estimate (`batch`): the heading model and the survey's
        calibration, then the robust weight of each loop and fix; those below `reject_weight`
        are dropped and the graph solved once more."""
        try:
            return self._solve()
        except RuntimeError as err:
            raise _graph_error(err) from None

    def _parts(self) -> BatchGraphs:
        return BatchGraphs(self.cfg, initial=np.array(self.initial).reshape(-1, 4, 4),
                           odometry=self.odometry,
                           loops=list(self.loops), fixes=list(self.fixes), absolute=self.absolute,
                           start=self.start, batch=self.batch)

    def _solve(self) -> GraphResult:
        self.update()
        n = len(self.initial)
        if n == 0:  # no keyframes (a survey too short or too sparse): nothing to solve
            none, no = np.zeros((0, 4, 4)), np.zeros(0, dtype=bool)
            return GraphResult(poses=none, online_poses=none, initial_error=0.0, final_error=0.0,
                               loop_weights=np.zeros(0), kept=no, lone=no)
        online = self._isam.calculateEstimate()
        out = solve_batch(self._parts(), online, support_keyframes=self.support_keyframes)
        poses = _poses(out.values, n)
        start = _values(self.initial)
        if out.heading is not None:
            start = heading_values(out.heading.model, n, start)
        outcomes = tuple(FixOutcome(fix=f, before_m=f.residual_m(self.initial[f.k]),
                                    after_m=f.residual_m(poses[f.k]), weight=float(w), kept=bool(k))
                         for f, w, k in zip(self.fixes, out.fix_weights, out.kept_fixes))
        return GraphResult(poses=poses, online_poses=_poses(online, n),
                           initial_error=float(out.graph.error(start)),
                           final_error=float(out.graph.error(out.values)),
                           loop_weights=out.loop_weights, kept=out.kept, lone=out.lone,
                           heading=out.heading, calibration=out.calibration, fixes=outcomes)

    def drop_reasons(self, result: GraphResult) -> list[str | None]:
        """Per loop factor, in the order added: why the solve disowned it, or None if kept."""
        return [None if kept else
                f"graph: lone (no kept loop joins keyframes within {self.support_keyframes} of "
                "both its ends)" if lone else
                f"graph: robust weight {weight:.3f} < {self.cfg.reject_weight} (disagrees with "
                "the rest)"
                for weight, kept, lone in zip(result.loop_weights, result.kept, result.lone)]

    def write_g2o(self, path: Path, result: GraphResult) -> Path:
        """graph.g2o of the solved graph: the odometry as the batch solve took it (with the
        heading states' correction of each edge's yaw, where there are any), the loops
        `result` kept, at `result`'s poses (so that an optimiser reading it starts near its
        own minimum; g2o holds no fix, heading or depth factor)."""
        parts = self._parts()
        cal = None if result.calibration is None else result.calibration.calibration
        odometry = parts.odometry_edges(cal)
        if result.heading is not None:
            odometry = result.heading.corrected_odometry(odometry, self.batch.track,
                                                         np.array(self.initial))
        kept = [e for e, k in zip(parts.loop_edges(cal), result.kept) if k]
        return write_g2o(path, odometry, kept, result.poses)


def lone_loops(loops: list[Edge], kept: np.ndarray, reach: int) -> np.ndarray:
    """Which of the `kept` loops no other kept loop confirms: none joins keyframes within
    `reach` of both its ends (0: none is lone). A revisit is a revisit for the neighbours of
    its keyframes too (their crops share most of the ground), so a true loop comes with
    others; a lone one is a registration nothing else agrees with. Repeated until no loop
    is left leaning on a lone one."""
    lone = np.zeros(len(loops), dtype=bool)
    if reach <= 0:
        return lone
    steps = range(-reach, reach + 1)
    while True:
        live = np.flatnonzero(kept & ~lone)
        count = Counter((loops[n].i, loops[n].j) for n in live)
        alone = [n for n in live if sum(count[loops[n].i + a, loops[n].j + b]
                                        for a in steps for b in steps) == 1]  # only itself
        if not alone:
            return lone
        lone[alone] = True


def _values(poses):
    """gtsam Values holding X(k) = poses[k]."""
    import gtsam
    from gtsam.symbol_shorthand import X

    values = gtsam.Values()
    for k, T in enumerate(poses):
        values.insert(X(k), clean_pose(T))
    return values


def _graph_error(err: RuntimeError) -> BathyslamError:
    """gtsam's errors on an ill-posed graph as one line."""
    lines = [line for line in str(err).splitlines() if line.strip()]
    return BathyslamError(f"pose graph: gtsam could not solve it ({' '.join(lines[:2])})")


def optimise(initial: np.ndarray, odometry: list[Edge], loops: list[Edge],
             cfg: GraphConfig, *, support_keyframes: int = 0,
             absolute: Absolute = NO_ABSOLUTE, batch: BatchModel | None = None,
             start: StartPrior | None = None, fixes: tuple[Fix, ...] = ()) -> GraphResult:
    """The whole graph at once: keyframes in survey order, each loop entering with its later
    keyframe, one iSAM2 update per keyframe, then `PoseGraph.solve`; loop weights in the
    order of `loops`."""
    graph = PoseGraph.from_config(cfg, support_keyframes=support_keyframes, absolute=absolute,
                                  batch=batch, start=start, fixes=fixes)
    order = sorted(range(len(loops)), key=lambda n: loops[n].j)
    at = 0
    for k in range(len(initial)):
        graph.add_keyframe(initial[k], odometry[k - 1] if k else None)
        while at < len(order) and loops[order[at]].j == k:
            graph.add_loop(loops[order[at]])
            at += 1
        graph.update()
    result = graph.solve()
    back = np.argsort(order)
    return replace(result, loop_weights=result.loop_weights[back], kept=result.kept[back],
                   lone=result.lone[back])


def robust_weight(factor, values) -> float:
    """Robust weight of a loop's (or a fix's) factor at `values` (1 without a kernel)."""
    model = factor.noiseModel()
    if not hasattr(model, "robust"):
        return 1.0
    whitened = float(np.linalg.norm(model.noise().whiten(factor.unwhitenedError(values))))
    return float(model.robust().weight(whitened))


def write_g2o(path: Path, odometry: list[Edge], loops: list[Edge], poses: np.ndarray) -> Path:
    """graph.g2o with the base Gaussians (gtsam.writeG2o rejects robust models; it also
    drops the prior and writes keys as bare indices; g2o has no depth or tilt factor)."""
    import gtsam

    graph = gtsam.NonlinearFactorGraph()
    for e in [*odometry, *loops]:
        graph.add(_factor(e, None))
    values = _values(poses)
    with atomic_path(path) as tmp:
        gtsam.writeG2o(graph, values, str(tmp))
    return path

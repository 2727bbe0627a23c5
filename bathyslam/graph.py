"""The pose graph (DESIGN.md, Pose graph): keyframe poses in gtsam, solved by iSAM2.

A prior on the first keyframe, BetweenFactorPose3 odometry with the DR relative covariance,
a depth factor on every keyframe (the pressure sensor measures depth absolutely: with
relative factors only, loops walked the Antarctica-sized survey's keyframes 24 m off in
depth, and 1 deg in tilt, by its end), optionally a tilt factor (gravity), and
BetweenFactorPose3 loop factors under a robust kernel (Cauchy by default). `PoseGraph`
grows in survey order and iSAM2 gets only the new factors at each update, as an online
system's would (the SLAM core searches the next keyframes in that estimate); an optional
batch solve (Levenberg-Marquardt, or GNC) polishes the result, with the DVL's scale error
as one number for all the odometry (`OdometryScale`) where iSAM2 has it as noise on each
edge. Loops whose robust weight at the solution falls below `reject_weight` (they disagree
with the odometry and the other loops) are dropped and the graph solved once more; the
solution is then turned to the compass's north over the whole survey (`north`).
Covariances are in gtsam's Pose3 tangent order [rot, trans].
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from bathyslam.config import GraphConfig
from bathyslam.errors import BathyslamError
from bathyslam.north import NorthFit, fit_north, turned
from bathyslam.outputs import atomic_path


LOOP_ITERATIONS = 20  # most extra iSAM2 iterations after an update that added loops
SETTLED_M = 0.01  # ... stopping once no keyframe moves more than this
FREE_M = 1e6  # sigma of the horizontal axes of the depth factor: no constraint


@dataclass(frozen=True)
class Edge:
    """A relative-pose measurement T_i^-1 T_j between keyframes i < j, covariance in frame j."""

    i: int
    j: int
    T: np.ndarray  # (4, 4)
    covariance: np.ndarray  # (6, 6) [rot, trans]


@dataclass(frozen=True)
class Absolute:
    """How well dead reckoning knows what it measures absolutely at every keyframe: the
    tilt (roll and pitch, from gravity; rad) and the depth (m). None: no factor for it."""

    tilt_rad: float | None
    depth_m: float | None

    def factors(self, k: int, dr_pose: np.ndarray) -> list:
        """Keyframe k's factors at its DR pose: the body-frame direction of up (yaw-free)
        and the world z."""
        import gtsam
        from gtsam.symbol_shorthand import X

        out = []
        if self.tilt_rad is not None:
            up = np.array([0.0, 0.0, 1.0])
            out.append(gtsam.AttitudeFactorPose3(
                X(k), gtsam.Unit3(up), gtsam.noiseModel.Isotropic.Sigma(2, self.tilt_rad),
                gtsam.Unit3(np.asarray(dr_pose[:3, :3], dtype=float).T @ up)))
        if self.depth_m is not None:
            sigmas = np.array([FREE_M, FREE_M, self.depth_m])  # x, y unconstrained
            out.append(gtsam.PoseTranslationPrior3D(
                X(k), np.asarray(dr_pose[:3, 3], dtype=float),
                gtsam.noiseModel.Diagonal.Sigmas(sigmas)))
        return out


NO_ABSOLUTE = Absolute(tilt_rad=None, depth_m=None)


@dataclass(frozen=True)
class OdometryScale:
    """The DVL's scale error is one number for the whole survey, not noise on each edge:
    the batch solve estimates it as one s (prior sigma `sigma`), every odometry translation
    measuring (1 + s) times the true one, with `covariances` (one per odometry edge, in
    order) that leave it out. iSAM2's edges keep it as per-edge noise: one variable in
    every odometry factor would tie all keyframes together."""

    sigma: float
    covariances: tuple[np.ndarray, ...]


@dataclass(frozen=True)
class GraphResult:
    """Optimised keyframe poses and how the solve went."""

    poses: np.ndarray  # (K, 4, 4) T_world_vehicle
    online_poses: np.ndarray  # (K, 4, 4) iSAM2's estimate before the batch solve
    initial_error: float  # graph error at the DR poses
    final_error: float
    loop_weights: np.ndarray  # (L,) robust weight of each loop at the solution (1 = trusted)
    kept: np.ndarray  # (L,) False for loops dropped for a weight below `reject_weight`, or lone
    lone: np.ndarray  # (L,) dropped because no other kept loop confirms them (`lone_loops`)
    north: NorthFit | None = None  # the turn taken out of `poses` (`compass_north`; None: off)
    odometry_scale_error: float | None = None  # s of `OdometryScale` at the solution (None: off)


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
        edges.append(Edge(k - 1, k, T, relative_covariance(int(pings[k - 1]), int(pings[k])) + floor))
    return edges


def _noise(cov: np.ndarray, cfg: GraphConfig | None):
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
                                    _noise(edge.covariance, robust))


def _rescaled(T: np.ndarray, factor: float) -> np.ndarray:
    """T with its translation times `factor`."""
    out = T.copy()
    out[:3, 3] *= factor
    return out


def _lm(graph, start):
    """gtsam's Levenberg-Marquardt from `start`, default parameters."""
    import gtsam

    return gtsam.LevenbergMarquardtOptimizer(graph, start, gtsam.LevenbergMarquardtParams()).optimize()


def _prior(pose: np.ndarray, cfg: GraphConfig):
    import gtsam
    from gtsam.symbol_shorthand import X

    sig = np.array([np.radians(cfg.prior_sigma_deg)] * 3 + [cfg.prior_sigma_m] * 3)
    return gtsam.PriorFactorPose3(X(0), clean_pose(pose), gtsam.noiseModel.Diagonal.Sigmas(sig))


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
                 absolute: Absolute = NO_ABSOLUTE, scale: OdometryScale | None = None) -> None:
        import gtsam

        self.cfg, self.support_keyframes, self.absolute = cfg, support_keyframes, absolute
        self.scale = scale
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(cfg.relinearize_threshold)
        params.relinearizeSkip = 1
        params.setFactorization("QR")  # Cholesky met "indeterminate system" on DR chains; QR did not
        self._isam = gtsam.ISAM2(params)
        self._new, self._values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        self.initial: list[np.ndarray] = []  # DR pose of each keyframe
        self.odometry: list[Edge] = []
        self.loops: list[Edge] = []
        self._estimate = np.zeros((0, 4, 4))
        self._new_loops = False

    @classmethod
    def from_config(cls, cfg: GraphConfig, *, support_keyframes: int,
                    absolute: Absolute = NO_ABSOLUTE, scale: OdometryScale | None = None
                    ) -> "PoseGraph":
        """`support_keyframes`: how far (in keyframes) a loop's ends may be from another
        loop's for it to confirm this one, with `lone_loops: drop` (0: never dropped);
        `absolute`: the DR's tilt and depth sigmas, each kept only if `cfg` asks for it;
        `scale`: the odometry's shared scale error, kept with `odometry_scale` and a batch
        solve."""
        absolute = Absolute(tilt_rad=absolute.tilt_rad if cfg.tilt_factor else None,
                            depth_m=absolute.depth_m if cfg.depth_factor else None)
        keep = cfg.odometry_scale and cfg.batch != "none" and scale is not None and scale.sigma > 0
        return cls(cfg, support_keyframes=support_keyframes if cfg.lone_loops == "drop" else 0,
                   absolute=absolute, scale=scale if keep else None)

    def __len__(self) -> int:
        return len(self.initial)

    def add_keyframe(self, dr_pose: np.ndarray, odometry: Edge | None = None) -> int:
        """Keyframe k (the next id) at its DR pose: its depth (and tilt) factors, a prior
        for the first, else the odometry edge from k - 1, with the guess k - 1's current
        estimate composed with it."""
        from gtsam.symbol_shorthand import X

        k = len(self.initial)
        if k == 0:
            self._new.add(_prior(dr_pose, self.cfg))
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
        """The optional batch polish of iSAM2's estimate, then the robust weight of each
        loop; loops below `reject_weight` are dropped and the graph solved once more."""
        try:
            return self._solve()
        except RuntimeError as err:
            raise _graph_error(err) from None

    def _solve(self) -> GraphResult:
        import gtsam

        self.update()
        cfg, n, loops = self.cfg, len(self.initial), self.loops
        if n == 0:  # no keyframes (a survey too short or too sparse): nothing to solve
            none, no = np.zeros((0, 4, 4)), np.zeros(0, dtype=bool)
            return GraphResult(none, none, 0.0, 0.0, np.zeros(0), no, no)
        online = self._isam.calculateEstimate()
        estimate, scale_error = online, 0.0
        if self.scale is not None:
            estimate, scale_error = self._profile_scale(loops, online)
        full = self._graph(loops, scale_error=scale_error)
        if cfg.batch == "lm":
            estimate = _lm(full, estimate)
        elif cfg.batch == "gnc":
            estimate = self._gnc(estimate, scale_error)
        weights = np.array([_weight(_factor(e, cfg), estimate, cfg) for e in loops])
        kept = weights >= cfg.reject_weight
        lone = lone_loops(loops, kept, self.support_keyframes)
        kept &= ~lone
        if not kept.all():  # drop the loops the solution disowns and solve once more without them
            full = self._graph([e for e, k in zip(loops, kept) if k], scale_error=scale_error)
            estimate = _lm(full, estimate)
            weights = np.where(kept, [_weight(_factor(e, cfg), estimate, cfg) for e in loops],
                               weights)
        poses, north = _poses(estimate, n), None
        if cfg.compass_north:
            north = fit_north(poses, np.array(self.initial))
            poses = turned(poses, north.turn_rad)
        return GraphResult(poses=poses, online_poses=_poses(online, n),
                           initial_error=float(full.error(_values(self.initial))),
                           final_error=float(full.error(estimate)), loop_weights=weights,
                           kept=kept, lone=lone, north=north,
                           odometry_scale_error=None if self.scale is None else scale_error)

    def _graph(self, loops: list[Edge], *, robust: bool = True, scale_error: float = 0.0):
        """Prior, absolute factors, odometry and `loops` (under the kernel if `robust`) as
        one factor graph, for the batch solves; the loops come last. With `OdometryScale`,
        the odometry's translations are divided by 1 + `scale_error` and its covariances
        leave the scale error out."""
        import gtsam

        graph = gtsam.NonlinearFactorGraph()
        graph.add(_prior(self.initial[0], self.cfg))
        for k, pose in enumerate(self.initial):
            for factor in self.absolute.factors(k, pose):
                graph.add(factor)
        for e in self._odometry(scale_error):
            graph.add(_factor(e, None))
        for e in loops:
            graph.add(_factor(e, self.cfg if robust else None))
        return graph

    def _odometry(self, scale_error: float) -> list[Edge]:
        """The odometry edges as the batch solve takes them: with `OdometryScale`, their
        translations divided by 1 + `scale_error` and their covariances without the scale
        term; else as iSAM2 has them."""
        if self.scale is None:
            return self.odometry
        return [Edge(e.i, e.j, _rescaled(e.T, 1.0 / (1.0 + scale_error)), cov)
                for e, cov in zip(self.odometry, self.scale.covariances, strict=True)]

    def write_g2o(self, path: Path, result: GraphResult) -> Path:
        """graph.g2o of the solved graph: the odometry as the batch solve took it, the loops
        `result` kept, at `result`'s poses (so that an optimiser reading it starts at its
        own minimum, up to the prior and north's turn)."""
        return write_g2o(path, self._odometry(result.odometry_scale_error or 0.0),
                         [e for e, k in zip(self.loops, result.kept) if k], result.poses)

    def _profile_scale(self, loops: list[Edge], start) -> tuple[object, float]:
        """The odometry's scale error s that minimises the graph's error at its best poses
        for that s, plus s's prior. That error is near quadratic in s (s is small): the
        parabola through s = -sigma, 0, +sigma (an LM solve each, from the last) finds it,
        a second through its minimum and sigma / 10 either side refines it; kept within
        3 sigma, and left where the curve opens downwards (no information on s: 0 in the
        first round). Returns the poses at the last solve and s. (A variable s in every
        odometry factor would need a Python factor, which gtsam calls with a copy of all
        the values: O(keyframes^2).)"""
        sigma, s, estimate = self.scale.sigma, 0.0, start
        for step in (sigma, sigma / 10):
            errors = []
            for at in (s, s - step, s + step):
                graph = self._graph(loops, scale_error=at)
                estimate = _lm(graph, estimate)
                errors.append(graph.error(estimate) + 0.5 * (at / sigma) ** 2)
            curve = errors[2] + errors[1] - 2 * errors[0]  # 2 a step^2
            if curve <= 0:
                break
            s = float(np.clip(s - step * (errors[2] - errors[1]) / (2 * curve),
                              -3 * sigma, 3 * sigma))
        return estimate, s

    def _gnc(self, start, scale_error: float = 0.0):
        """Graduated non-convexity over Gaussian loops; all other factors are known inliers."""
        import gtsam

        graph = self._graph(self.loops, robust=False, scale_error=scale_error)
        params = gtsam.GncLMParams()
        params.setKnownInliers(list(range(graph.size() - len(self.loops))))
        return gtsam.GncLMOptimizer(graph, start, params).optimize()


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
             absolute: Absolute = NO_ABSOLUTE, scale: OdometryScale | None = None) -> GraphResult:
    """The whole graph at once: keyframes in survey order, each loop entering with its later
    keyframe, one iSAM2 update per keyframe, then `PoseGraph.solve`; loop weights in the
    order of `loops`."""
    graph = PoseGraph.from_config(cfg, support_keyframes=support_keyframes, absolute=absolute,
                                  scale=scale)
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


def _weight(factor, values, cfg: GraphConfig) -> float:
    """Robust weight of a loop factor at `values` (1 for a plain Gaussian)."""
    if cfg.robust_kernel == "none":
        return 1.0
    model = factor.noiseModel()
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

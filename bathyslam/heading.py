"""Dead reckoning's heading error as states of the batch pose graph, its model chosen by the data.

The DR heading at keyframe k errs by e_k = b_k + a cos psi_k + b sin psi_k + w_k:
- b, a random walk from keyframe to keyframe (variance `walk` per metre travelled) that
  starts at N(0, start^2), the heading's stated error at the start: an INS's or gyro's bias
  wandering from its alignment, or, with no walk, a compass's constant offset;
- a cos psi + b sin psi, a magnetic compass's deviation (hard iron), (a, b) ~ N(0, dev^2);
- w, white noise.
Every keyframe's DR heading is then a measurement: yaw(X_k) + b_k + d(psi_k) - yaw_DR_k = w_k,
a gtsam `LinearContainerFactor` linearised at the DR pose (yaw is linear in the rotation's
tangent for a pure turn; a few degrees of tilt change it by 1e-4 rad), b_k doubles tied by
`BetweenFactorDouble`, the deviation one Vector2; the odometry's relative yaw is left free
(it is the difference of the same DR headings). Which of these terms the survey has is not
assumed: `choose` keeps the walk, the white noise and the deviation term that maximise the
graph's Laplace evidence, so a wandering bias keeps its calibrated start (the turn of the
whole solution is then the start's), and a compass's deviation, fitted out, leaves its
headings' mean as north.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Callable

import numpy as np

# the models' grids, a half decade apart: walks 1e-3 .. 1e2 deg^2/km (a navigation-grade INS's
# to a wandering MEMS gyro's at 2 m/s), white noise 0.003 .. 1 deg
WALKS_RAD2_PER_M = tuple(np.radians(1.0) ** 2 * 10.0 ** (e / 2) / 1000.0 for e in range(-6, 5))
WHITES_RAD = tuple(np.radians(10.0 ** (e / 2)) for e in range(-5, 1))
DEVIATION_EVIDENCE = 3.0  # log Bayes factor the deviation term must win by ("strong", Kass and
# Raftery 1995): a wandering bias can alias onto cos / sin of headings flown in time order


@dataclass(frozen=True)
class HeadingModel:
    """The heading error's terms (rad; the walk in rad^2 per metre; deviation 0: none)."""

    start_rad: float
    walk_rad2_per_m: float
    white_rad: float
    deviation_rad: float = 0.0

    @property
    def name(self) -> str:
        return "random walk + compass deviation" if self.deviation_rad > 0 else "random walk"

    def summary(self) -> dict:
        """The model in the units people read (report.json)."""
        return {"model": self.name, "start_sigma_deg": float(np.degrees(self.start_rad)),
                "walk_deg2_per_km": float(np.degrees(np.sqrt(self.walk_rad2_per_m)) ** 2 * 1000),
                "white_deg": float(np.degrees(self.white_rad)),
                "deviation_sigma_deg": float(np.degrees(self.deviation_rad))}


@dataclass(frozen=True)
class HeadingTrack:
    """What the heading factors take from dead reckoning at the keyframes."""

    yaw_rad: np.ndarray  # (K,) DR yaw, ENU
    jacobians: np.ndarray  # (K, 6) d yaw / d Pose3 tangent [rot, trans] at the DR pose
    steps_m: np.ndarray  # (K - 1,) distance travelled between consecutive keyframes

    @classmethod
    def of(cls, dr_poses: np.ndarray, distance_m: np.ndarray) -> "HeadingTrack":
        """From the keyframes' DR poses (K, 4, 4) and travelled distances (K,)."""
        return cls(yaw_rad=_yaw(dr_poses[:, :3, :3]), jacobians=yaw_jacobians(dr_poses[:, :3, :3]),
                   steps_m=np.maximum(np.diff(distance_m), 0.0))

    def __len__(self) -> int:
        return len(self.yaw_rad)


def _yaw(R: np.ndarray) -> np.ndarray:
    return np.arctan2(R[..., 1, 0], R[..., 0, 0])


def yaw_jacobians(R: np.ndarray, eps: float = 1e-7) -> np.ndarray:
    """(K, 6): d yaw(R exp(omega)) / d omega at omega = 0, then three zeros (the translation),
    by central differences (Pose3's tangent is [rot, trans], rotations on the right)."""
    out = np.zeros((len(R), 6))
    for a in range(3):
        w = np.zeros(3)
        w[a] = eps
        plus, minus = _rodrigues(w), _rodrigues(-w)
        out[:, a] = np.angle(np.exp(1j * (_yaw(R @ plus) - _yaw(R @ minus)))) / (2 * eps)
    return out


def _rodrigues(w: np.ndarray) -> np.ndarray:
    theta = np.linalg.norm(w)
    K = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]]) / theta
    return np.eye(3) + math.sin(theta) * K + (1 - math.cos(theta)) * K @ K


def heading_measurements(model: HeadingModel, track: HeadingTrack, dr_poses: np.ndarray) -> list:
    """One heading measurement per keyframe (they depend on the model's white noise and
    whether it has a deviation only)."""
    import gtsam
    from gtsam.symbol_shorthand import B, D, X

    from bathyslam.graph import clean_pose

    white = gtsam.noiseModel.Isotropic.Sigma(1, model.white_rad)
    deviation = model.deviation_rad > 0
    out = []
    for k in range(len(track)):
        lin = gtsam.Values()
        lin.insert(X(k), clean_pose(dr_poses[k]))
        lin.insert(B(k), 0.0)
        J = track.jacobians[k].reshape(1, 6)
        if deviation:
            lin.insert(D(0), np.zeros(2))
            psi = track.yaw_rad[k]
            linear = gtsam.JacobianFactor(X(k), J, B(k), np.ones((1, 1)), D(0),
                                          np.array([[np.cos(psi), np.sin(psi)]]), np.zeros(1),
                                          white)
        else:
            linear = gtsam.JacobianFactor(X(k), J, B(k), np.ones((1, 1)), np.zeros(1), white)
        out.append(gtsam.LinearContainerFactor(linear, lin))
    return out


def heading_chain(model: HeadingModel, track: HeadingTrack) -> list:
    """The start's prior on the bias, the walk between consecutive biases and (with a
    deviation) its prior."""
    import gtsam
    from gtsam.symbol_shorthand import B, D

    out = [gtsam.PriorFactorDouble(B(0), 0.0, gtsam.noiseModel.Isotropic.Sigma(1, model.start_rad))]
    for k, sigma in enumerate(walk_sigmas(model, track), start=1):
        out.append(gtsam.BetweenFactorDouble(B(k - 1), B(k), 0.0,
                                             gtsam.noiseModel.Isotropic.Sigma(1, sigma)))
    if model.deviation_rad > 0:
        sigma = gtsam.noiseModel.Isotropic.Sigma(2, model.deviation_rad)
        out.append(gtsam.PriorFactorVector(D(0), np.zeros(2), sigma))
    return out


def walk_sigmas(model: HeadingModel, track: HeadingTrack) -> np.ndarray:
    """(K - 1,) sigma of each step of the bias walk (floored, so that a keyframe reached
    without travel keeps a well-posed factor)."""
    return np.sqrt(model.walk_rad2_per_m * track.steps_m + 1e-12)


def heading_values(model: HeadingModel, n: int, values=None):
    """gtsam Values (a copy of `values`, or new) with the model's states at 0 where missing,
    and no deviation state where the model has none."""
    import gtsam
    from gtsam.symbol_shorthand import B, D

    out = gtsam.Values() if values is None else gtsam.Values(values)
    for k in range(n):
        if not out.exists(B(k)):
            out.insert(B(k), 0.0)
    if model.deviation_rad > 0 and not out.exists(D(0)):
        out.insert(D(0), np.zeros(2))
    elif model.deviation_rad == 0 and out.exists(D(0)):
        out.erase(D(0))
    return out


def log_normaliser(model: HeadingModel, track: HeadingTrack) -> float:
    """sum of log sigma over the model's Gaussian factors: the part of the evidence's
    normalising constants that depends on the model."""
    out = len(track) * math.log(model.white_rad) + math.log(model.start_rad)
    out += float(np.sum(np.log(walk_sigmas(model, track))))
    if model.deviation_rad > 0:
        out += 2 * math.log(model.deviation_rad)
    return out


def laplace_evidence(graph, values, normaliser: float) -> float:
    """log p(measurements | model) to a constant, Laplace's approximation at the solution
    `values`: -error - log|R| - `normaliser`, R the square-root information (gtsam's
    multifrontal elimination of the linearised graph)."""
    tree = graph.linearize(values).eliminateMultifrontal()
    return -graph.error(values) - tree.logDeterminant() - normaliser


@dataclass(frozen=True)
class HeadingFit:
    """The model kept, the DR heading error it gives each keyframe at the solution, its
    deviation, and how many models were tried."""

    model: HeadingModel
    error_rad: np.ndarray  # (K,) e_k - w_k: the bias plus the deviation at keyframe k
    deviation_rad: tuple[float, float]  # (a, b); zeros without the term
    evidence: tuple[tuple[str, float], ...]  # (model, log evidence less the best's) per model

    def at(self, values, track: HeadingTrack) -> "HeadingFit":
        """The same model with its states read from `values`."""
        return replace(self, **_states(self.model, track, values))

    def corrected_odometry(self, odometry: list, track: HeadingTrack, dr_poses: np.ndarray
                           ) -> list:
        """Odometry edges with each relative yaw corrected by the states' change of heading
        error and the model's sigma of it (white at both ends plus the walk): the odometry
        as the states make it, for a graph without them (g2o)."""
        from bathyslam.graph import Edge

        out = []
        sig2 = 2 * self.model.white_rad**2 + walk_sigmas(self.model, track) ** 2
        up = np.array([0.0, 0.0, 1.0])
        for e, s2 in zip(odometry, sig2, strict=True):
            T = e.T.copy()
            turn = self.error_rad[e.i] - self.error_rad[e.j]  # R_i^T Rz(e_i - e_j) R_j
            if turn:
                axis = dr_poses[e.j][:3, :3].T @ up  # world z in frame j
                T[:3, :3] = T[:3, :3] @ _rodrigues(turn * axis)
            cov = e.covariance.copy()
            cov[2, :] = cov[:, 2] = 0.0
            cov[2, 2] = s2
            out.append(Edge(e.i, e.j, T, cov))
        return out

    def summary(self) -> dict:
        return {**self.model.summary(),
                "deviation_deg": [float(np.degrees(v)) for v in self.deviation_rad],
                "start_error_deg": float(np.degrees(self.error_rad[0])),
                "error_range_deg": [float(np.degrees(self.error_rad.min())),
                                    float(np.degrees(self.error_rad.max()))],
                "evidence": [{"model": m, "log_evidence": round(v, 2)} for m, v in self.evidence]}


def _states(model: HeadingModel, track: HeadingTrack, values) -> dict:
    """`error_rad` and `deviation_rad` of the states in `values`."""
    from gtsam.symbol_shorthand import B, D

    bias = np.array([values.atDouble(B(k)) for k in range(len(track))])
    dev = np.asarray(values.atVector(D(0))) if model.deviation_rad > 0 else np.zeros(2)
    psi = track.yaw_rad
    return {"error_rad": bias + dev[0] * np.cos(psi) + dev[1] * np.sin(psi),
            "deviation_rad": (float(dev[0]), float(dev[1]))}


# (model, a nearby model's solution to start from or None) -> (graph, values at its solution)
Solve = Callable[[HeadingModel, object], tuple[object, object]]
MODES = ("auto", "random_walk", "compass")


def choose(base: HeadingModel, track: HeadingTrack, solve: Solve, *, mode: str = "auto",
           deviation_rad: float) -> tuple[HeadingFit, object, object]:
    """The heading model of the highest Laplace evidence: the walk and the white noise climbed
    to on `WALKS_RAD2_PER_M` and `WHITES_RAD` from `base` (a step up or down either at a
    time, while one gains), then again with the compass deviation (prior sigma
    `deviation_rad`), kept only if it wins by `DEVIATION_EVIDENCE`. `mode` "random_walk"
    never tries the deviation; "compass" forces it on with no walk (the compass-only
    assumption: deviation plus white noise about one offset). `base` with a deviation starts
    the climb with it. Each step's model is solved from the solution of the model it steps
    from (a few LM iterations, not a solve from the start). Returns the fit, and the kept
    model's graph and solution."""
    scores: dict[HeadingModel, tuple[float, object, object]] = {}

    def score(model: HeadingModel, near: HeadingModel | None = None) -> float:
        if model not in scores:
            graph, values = solve(model, scores[near][2] if near in scores else None)
            scores[model] = (laplace_evidence(graph, values, log_normaliser(model, track)),
                             graph, values)
        return scores[model][0]

    def climb(model: HeadingModel, walks: tuple[float, ...] = WALKS_RAD2_PER_M,
              near: HeadingModel | None = None) -> HeadingModel:
        score(model, near)
        while True:
            w, v = walks.index(model.walk_rad2_per_m), WHITES_RAD.index(model.white_rad)
            steps = [replace(model, walk_rad2_per_m=walks[i]) for i in (w - 1, w + 1)
                     if 0 <= i < len(walks)]
            steps += [replace(model, white_rad=WHITES_RAD[i]) for i in (v - 1, v + 1)
                      if 0 <= i < len(WHITES_RAD)]
            here = model
            best = max([model, *steps], key=lambda m: score(m, here))
            if best == model:
                return model
            model = best

    start = replace(base, white_rad=_nearest(WHITES_RAD, base.white_rad),
                    walk_rad2_per_m=_nearest(WALKS_RAD2_PER_M, base.walk_rad2_per_m))
    if mode == "compass":
        best = climb(replace(start, deviation_rad=deviation_rad,
                             walk_rad2_per_m=WALKS_RAD2_PER_M[0]), walks=WALKS_RAD2_PER_M[:1])
    elif mode == "random_walk" or deviation_rad <= 0:
        best = climb(replace(start, deviation_rad=0.0))
    else:
        first = climb(start)  # with the deviation or without, as `base` has it
        other = climb(replace(first, deviation_rad=0.0 if first.deviation_rad else deviation_rad),
                      near=first)
        plain, compass = (other, first) if first.deviation_rad else (first, other)
        best = compass if score(compass) > score(plain) + DEVIATION_EVIDENCE else plain
    top, graph, values = scores[best]
    fit = HeadingFit(model=best, evidence=tuple((_label(m), s[0] - top) for m, s in scores.items()),
                     **_states(best, track, values))
    return fit, graph, values


def _label(model: HeadingModel) -> str:
    s = model.summary()
    return (f"{s['model']}: walk {s['walk_deg2_per_km']:.3g} deg^2/km, white "
            f"{s['white_deg']:.3g} deg")


def _nearest(grid: tuple[float, ...], value: float) -> float:
    """The grid value nearest `value` in log."""
    return min(grid, key=lambda g: abs(math.log(g) - math.log(max(value, 1e-30))))

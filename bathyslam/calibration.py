"""The survey's calibration: the DVL's scale error s (at the start, and its drift along the
track) and yaw misalignment m, and the swath's across-track scale error w (the sonar's sound
speed), estimated with the poses in the batch solve.

Dead reckoning's displacements are M = (1 + s) Rz(m) times the true ones (the DVL's velocity
scaled and turned in the vehicle frame), so the batch solve takes every odometry translation as
M^-1 times its measurement, s at the edge's distance along the track. The crops are placed by
dead reckoning and the sonar, so each is distorted about its keyframe: a point seen from ping t
at across-track offset a lies (s I + m J)(p_t - p_k) + w a off, p the DR track and J the
quarter turn about z. A loop's measured translation t is then off by
(s_A I + m J) b_A + (s_B I + m J) b_B + w (t - b_A - b_B), b_X = u_X u_X^T h, h = t / 2 (the
overlap's centre) and u each keyframe's track direction (the along-track part of the way from
each keyframe to the overlap; the rest is across). Left in, the loops' along-track components
carry DR's own scale, and the graph found 8-28 % of the DVL's error. Regressed on the loops'
true errors of the 2 % scale family, the coefficients of b (scale and misalignment) and of
t - b came out 0.0205, 0.0003 and 0.0036 (the simulator's refraction stretches each crop
0.36 % across its track), and the rms error 0.90 -> 0.18 m.

With loops and odometry alone only s - w is seen: a loop compares the DVL's way between two
tracks with the sonar's, and the along-track stretch of the crops cancels the scale there.
So w is estimated only where fixes give the survey an absolute length (`CalibrationPrior`
with its sigma 0 otherwise); without, the sonar is the metric reference and s the DVL's scale
against it.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Callable

import numpy as np
from scipy.stats import chi2

QUARTER = np.array([[0.0, -1.0], [1.0, 0.0]])  # J: a quarter turn about z, in the plane
WALKS_PER_SQRT_KM = (0.0, 0.001, 0.003, 0.01)  # the drift's random walks the evidence chooses from


@dataclass(frozen=True)
class Calibration:
    """The DVL's scale error at the start and yaw misalignment (rad), the swath's across-track
    scale error, and the DVL scale's departure from its start at each knot after the first
    (piecewise linear in the distance travelled)."""

    scale: float = 0.0
    misalignment_rad: float = 0.0
    swath_scale: float = 0.0
    knots_m: tuple[float, ...] = ()  # distances of the drift's knots, the first 0
    drift: tuple[float, ...] = ()  # one per knot after the first

    def vector(self) -> np.ndarray:
        return np.array([self.scale, self.misalignment_rad, self.swath_scale, *self.drift])

    def with_vector(self, x: np.ndarray) -> "Calibration":
        return replace(self, scale=float(x[0]), misalignment_rad=float(x[1]),
                       swath_scale=float(x[2]), drift=tuple(float(v) for v in x[3:]))

    def scale_at(self, distance_m: np.ndarray | float) -> np.ndarray:
        """The DVL's scale error at distances along the track."""
        if not self.drift:
            return np.full(np.shape(distance_m), self.scale)
        return self.scale + np.interp(distance_m, self.knots_m, (0.0, *self.drift))

    def true_translation(self, t_body: np.ndarray, distance_m: np.ndarray | float) -> np.ndarray:
        """Odometry translations (body frame, (..., 3)) measured `distance_m` along the track,
        as the calibrated DVL would have measured them: M^-1 t, horizontally."""
        c, s = np.cos(self.misalignment_rad), np.sin(self.misalignment_rad)
        out = np.array(t_body, dtype=float)
        turned = out[..., :2] @ np.array([[c, -s], [s, c]])  # Rz(-m) t, row by row
        out[..., :2] = turned / (1.0 + self.scale_at(distance_m))[..., None]
        return out

    def loop_offset(self, t_world: np.ndarray, b_i: np.ndarray, b_j: np.ndarray,
                    distances_m: np.ndarray) -> np.ndarray:
        """(..., 2) what the crops' distortion adds to loops' horizontal translations t
        (world, (..., 2)), their along-track parts b_i, b_j (`loop_distortion`), their
        keyframes at `distances_m` (..., 2)."""
        s = self.scale_at(np.asarray(distances_m, dtype=float))
        m = self.misalignment_rad

        def distorted(b: np.ndarray, scale: np.ndarray) -> np.ndarray:  # (s I + m J) b
            return scale[..., None] * b + m * np.stack([-b[..., 1], b[..., 0]], axis=-1)

        return (distorted(b_i, s[..., 0]) + distorted(b_j, s[..., 1])
                + self.swath_scale * (t_world - b_i - b_j))

    def summary(self) -> dict:
        out = {"scale": float(self.scale),
               "misalignment_deg": float(np.degrees(self.misalignment_rad)),
               "swath_scale": float(self.swath_scale)}
        if self.drift:
            s = self.scale_at(np.asarray(self.knots_m))
            out.update(scale_range=[float(s.min()), float(s.max())],
                       scale_at_knots=[round(float(v), 6) for v in s],
                       knots_m=[round(float(k), 1) for k in self.knots_m])
        return out


NONE = Calibration()


@dataclass(frozen=True)
class CalibrationPrior:
    """Prior sigmas of the calibration's terms (0: that term held at 0), and the drift's
    knots; the drift's walk is chosen by the evidence from `WALKS_PER_SQRT_KM` (only 0 where
    there are fewer than two knots)."""

    scale: float
    misalignment_rad: float
    swath_scale: float = 0.0
    knots_m: tuple[float, ...] = ()

    def start(self) -> Calibration:
        """The calibration at 0 with this prior's knots."""
        return Calibration(knots_m=self.knots_m, drift=(0.0,) * max(len(self.knots_m) - 1, 0))

    def information(self, walk_per_sqrt_m: float) -> tuple[np.ndarray, np.ndarray]:
        """The free terms (indices into `Calibration.vector`) and the prior's information
        over them (the terms' sigmas; the drift a random walk from 0 at the first knot)."""
        sig = np.array([self.scale, self.misalignment_rad, self.swath_scale])
        free = list(np.flatnonzero(sig > 0))
        n_drift = max(len(self.knots_m) - 1, 0) if walk_per_sqrt_m > 0 else 0
        free += list(range(3, 3 + n_drift))
        info = np.zeros((len(free), len(free)))
        fixed = [k for k in range(3) if sig[k] > 0]
        for c, k in enumerate(fixed):
            info[c, c] = 1.0 / sig[k] ** 2
        first = len(fixed)
        for k in range(n_drift):  # (d_k - d_{k-1})^2 / (walk^2 * spacing), d_0 = 0
            w = 1.0 / (walk_per_sqrt_m**2 * (self.knots_m[k + 1] - self.knots_m[k]))
            a = first + k
            info[a, a] += w
            if k:
                info[a - 1, a - 1] += w
                info[a, a - 1] -= w
                info[a - 1, a] -= w
        return np.array(free, dtype=int), info

    def penalty(self, cal: Calibration, walk_per_sqrt_m: float = 0.0) -> float:
        """0.5 x^T info x of the free terms (the graph error's units)."""
        free, info = self.information(walk_per_sqrt_m)
        x = cal.vector()[free]
        return float(0.5 * x @ info @ x)

    def steps(self) -> np.ndarray:
        """A small step of each term for the differences: a thousandth of its sigma (the
        drift's: of the scale's)."""
        base = np.array([self.scale, self.misalignment_rad, self.swath_scale])
        base = np.where(base > 0, base, max(self.scale, 1e-4))
        return 1e-3 * np.r_[base, np.full(max(len(self.knots_m) - 1, 0), base[0])]


def drift_knots(total_m: float, spacing_m: float, most: int) -> tuple[float, ...]:
    """Knots every `spacing_m` along a track of `total_m` (fewer, evenly spaced, beyond
    `most`), the last at its end; none for a track shorter than two spacings."""
    n = min(int(total_m // spacing_m), most)
    return tuple(np.linspace(0.0, total_m, n + 1)) if n >= 2 else ()


def loop_distortion(T_ij: np.ndarray, R_i: np.ndarray, u_i: np.ndarray, u_j: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray]:
    """(b_i, b_j), each (2,), of a loop i -> j (its measured relative pose T_ij, keyframe i's
    DR rotation, the keyframes' unit track directions, world frame): the along-track parts of
    the way from each keyframe to the overlap's centre."""
    half = 0.5 * (R_i @ T_ij[:3, 3])[:2]
    return u_i * (u_i @ half), u_j * (u_j @ half)


def corrected_loop(T_ij: np.ndarray, R_i: np.ndarray, b: tuple[np.ndarray, np.ndarray],
                   cal: Calibration, distances_m) -> np.ndarray:
    """Loops' relative poses ((..., 4, 4), keyframe i's DR rotations (..., 3, 3), their
    along-track parts, keyframes' distances (..., 2)) with the crops' distortion under `cal`
    taken out."""
    out = np.array(T_ij, dtype=float)
    t = np.einsum("...ij,...j->...i", R_i, out[..., :3, 3])[..., :2]
    offset = cal.loop_offset(t, b[0], b[1], np.asarray(distances_m, dtype=float))
    world = np.concatenate([offset, np.zeros(offset.shape[:-1] + (1,))], axis=-1)
    out[..., :3, 3] -= np.einsum("...ji,...j->...i", R_i, world)
    return out


def track_directions(dr_poses: np.ndarray, pings: np.ndarray, half_window: int = 5) -> np.ndarray:
    """(K, 2) unit horizontal direction of the DR track at each keyframe's ping (over
    +-`half_window` pings; the heading where the track does not move)."""
    n = len(dr_poses)
    a, b = np.maximum(pings - half_window, 0), np.minimum(pings + half_window, n - 1)
    d = dr_poses[b, :2, 3] - dr_poses[a, :2, 3]
    heading = dr_poses[pings, :2, 0]
    length = np.linalg.norm(d, axis=1, keepdims=True)
    d = np.where(length > 1e-6, d / np.maximum(length, 1e-12), heading)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


@dataclass(frozen=True)
class CalibrationFit:
    """The calibration found, the drift's walk the evidence chose (per sqrt metre), the log
    evidence of each walk tried, less the best's, and the fit's Mahalanobis distance from its
    prior; `disowned`: that distance was implausible, so the calibration is held at 0."""

    calibration: Calibration
    walk_per_sqrt_m: float
    evidence: tuple[tuple[float, float], ...]
    prior_distance: float = 0.0
    disowned: bool = False

    def summary(self) -> dict:
        return {**self.calibration.summary(),
                "drift_walk_per_sqrt_km": float(self.walk_per_sqrt_m * np.sqrt(1000.0)),
                "evidence": [{"walk_per_sqrt_km": float(w), "log_evidence": round(float(e), 2)}
                             for w, e in self.evidence],
                "prior_distance": round(self.prior_distance, 2), "disowned": self.disowned}


def estimate(build: Callable[[Calibration], object], values, prior: CalibrationPrior,
             optimise: Callable[[object, object], object], *, limit: float = 3.0,
             iterations: int = 6) -> tuple[CalibrationFit, object]:
    """The calibration that minimises the graph's least error at it plus its prior, jointly
    with the poses: Gauss-Newton on the calibration with the poses projected out (variable
    projection). Each round solves the graph `build(cal)` from `values` (`optimise`), linearises
    it there (gtsam's whitened sparse Jacobian A, residual -b, robust weights and all) and at a
    small step of each term (d b / d cal by differences), and takes the step of the joint linear
    least squares, min |A dx - G dc - b|^2 + prior, through its Schur complement (scipy's
    sparse LU of A^T A); for each walk of the drift, that linear model's Laplace evidence, the
    most evident walk's step taken; until a step is under `SETTLED` of the prior sigmas, the
    sigma'd terms held within `limit` sigmas; a fit implausibly far from its prior
    (`PLAUSIBLE`) is disowned. Returns the fit and the poses solved at it. A
    profile of the least error over a stencil of calibrations, tried first, failed where the
    robust kernels change the loops' weights between its points (a 2 deg misalignment came out
    +0.6 deg)."""
    cal = prior.start()
    graph = build(cal)
    values = optimise(graph, values)
    walks = [w / np.sqrt(1000.0) for w in WALKS_PER_SQRT_KM if w == 0 or len(prior.knots_m) > 1]
    if not len(prior.information(walks[-1])[0]):
        return CalibrationFit(cal, 0.0, ()), values
    steps = prior.steps()
    sigmas = np.r_[prior.scale, prior.misalignment_rad, prior.swath_scale]
    best = walks[0]
    for _ in range(iterations):
        A, b = sparse_system(graph.linearize(values))
        free, _ = prior.information(walks[-1])  # every term any walk frees
        G = np.empty((len(b), len(free)))
        for c, k in enumerate(free):
            x = cal.vector()
            x[k] += steps[k]
            G[:, c] = (sparse_system(build(cal.with_vector(x)).linearize(values))[1] - b) / steps[k]
        model = _LinearModel(A, G, b)
        tried = []
        x = cal.vector()
        for walk in walks:  # each walk's model: its terms free, the drift it leaves out at 0
            here, info = prior.information(walk)
            held = free[~np.isin(free, here)]
            tried.append((walk, *model.step(np.searchsorted(free, here), info, x[here],
                                             np.searchsorted(free, held), x[held])))
        top = max(e for _, e, _ in tried)
        best, _, step = max(tried, key=lambda t: t[1])
        here, _ = prior.information(best)
        x[here] += step
        x[free[~np.isin(free, here)]] = 0.0
        bounded = sigmas > 0
        x[:3][bounded] = np.clip(x[:3][bounded], -limit * sigmas[bounded], limit * sigmas[bounded])
        moved = np.abs(x - cal.vector())
        cal = cal.with_vector(x)
        graph = build(cal)
        values = optimise(graph, values)
        if np.all(moved < SETTLED * steps / 1e-3):
            break
    evidence = tuple((w * np.sqrt(1000.0), e - top) for w, e, _ in tried)
    distance = float(np.sqrt(2.0 * prior.penalty(cal, best)))
    if distance ** 2 > chi2.ppf(PLAUSIBLE, len(prior.information(best)[0])):
        held = prior.start()
        return (CalibrationFit(held, best, evidence, distance, disowned=True),
                optimise(build(held), values))
    return CalibrationFit(cal, best, evidence, distance), values


SETTLED = 0.01  # of the prior sigmas: a step smaller than this ends the estimate
PLAUSIBLE = 0.99  # a fit further from its prior than this chi-square quantile is disowned:
# the odometry's errors are something the calibration does not model (jumps, lost bottom lock)


class _LinearModel:
    """min |A dx - G dc - b|^2 over dx, for steps dc of columns of G: the projection
    (I - P), P onto A's columns, through one sparse LU of A^T A."""

    def __init__(self, A, G: np.ndarray, b: np.ndarray) -> None:
        from scipy.sparse.linalg import splu

        lu = splu((A.T @ A).tocsc())

        def residual(v: np.ndarray) -> np.ndarray:  # (I - P) v
            return v - A @ lu.solve(A.T @ v)

        self.rG = np.column_stack([residual(G[:, c]) for c in range(G.shape[1])])
        self.rb = residual(b)

    def step(self, cols: np.ndarray, info: np.ndarray, x: np.ndarray, held: np.ndarray,
             x_held: np.ndarray) -> tuple[float, np.ndarray]:
        """Log evidence (to a constant common to every prior) and the step dc of the terms
        `cols` under the prior of information `info` at their values x, the terms `held` moved
        from `x_held` to 0: with r0 = (I - P)(b - G_held x_held),
        ((I - P) G)^T (I - P) G dc + info dc = -((I - P) G)^T r0 - info x."""
        rG = self.rG[:, cols]
        r0 = self.rb - self.rG[:, held] @ x_held
        M = rG.T @ rG + info
        dc = np.linalg.solve(M, -rG.T @ r0 - info @ x)
        r = r0 + rG @ dc
        y = x + dc
        error = 0.5 * r @ r + 0.5 * y @ info @ y
        return -error - 0.5 * np.linalg.slogdet(M)[1] + 0.5 * np.linalg.slogdet(info)[1], dc


def sparse_system(linear) -> tuple[object, np.ndarray]:
    """(A, b) of a gtsam GaussianFactorGraph as a scipy CSC matrix and a vector: A from its
    `sparseJacobian_` (1-based triplets of [A | b] that leave out zeros, so b's column is there
    only where b is not all zero), b factor by factor, in the same row order."""
    from scipy.sparse import csc_matrix

    b = np.concatenate([linear.at(k).jacobian()[1] for k in range(linear.size())])
    i, j, v = linear.sparseJacobian_()
    i, j = i.astype(np.int64) - 1, j.astype(np.int64) - 1
    in_b = j == j.max() if np.any(b != 0) else np.zeros(len(j), dtype=bool)
    columns = int(j[~in_b].max()) + 1
    return csc_matrix((v[~in_b], (i[~in_b], j[~in_b])), shape=(len(b), columns)), b

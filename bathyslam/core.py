"""The SLAM core: keyframes in, loops searched where the current estimate puts them, iSAM2
updated as they arrive (DESIGN.md: detection, verification, pose graph).

Keyframes come in survey order, in windows of `graph.window_keyframes`. For each window:
its keyframes join the graph with their odometry factors and are placed by composing that
odometry onto the last estimate; each searches for candidates around that position, gated
by a bound on the sigma of its position relative to each candidate (`uncertainty`: the
shortest chain of DR and loop sigmas between them, so loops narrow the gate where they
tie the estimate down); the window's pairs are scored and its loops verified on the
executor, all at once;
the accepted ones become loop factors and iSAM2 gets only the new factors. A revisit that dead
reckoning has put hundreds of metres off is then searched where earlier loops have moved it;
with `pcss.place_search`, pairs whose crops are too far apart for PCSS (inside the gate, or
past it out to `pcss.place_gate_sigmas`, for DR whose sigma is understated) are proposed by
the position-free place score, and verified from its match.
Within a window no keyframe's search depends on another's result, so the window, not the
executor, fixes what is computed: serial, processes and dask give the same loops and poses.
The core never sees truth: evaluation reads its `SlamResult`.
"""

from __future__ import annotations

import time
from contextlib import contextmanager
from dataclasses import dataclass, replace
from functools import partial
from pathlib import Path
from typing import Callable, Iterator, Sequence

import numpy as np

from bathyslam.absolute import Absolute, Fix, StartPrior, keyframe_fixes
from bathyslam.calibration import CalibrationPrior, drift_knots, track_directions
from bathyslam.compute import Executor, SerialExecutor
from bathyslam.config import BathySlamConfig, keyframes_per_pass
from bathyslam.batch import BatchModel
from bathyslam.graph import Edge, GraphResult, PoseGraph, odometry_edges
from bathyslam.heading import HeadingModel, HeadingTrack
from bathyslam.journal import WindowJournal, WindowOutcome
from bathyslam.loops import LoopRecord
from bathyslam.navigation import DeadReckoning
from bathyslam.pcss.detector import LoopDetector
from bathyslam.pcss.features import FeatureMaps
from bathyslam.pcss.place import PlaceMatch, PlaceSearch
from bathyslam.registration import LoopVerifier
from bathyslam.submaps import Keyframe, overlap_reach_m
from bathyslam.uncertainty import PairSigma, RelativeSigma

Progress = Callable[[int, int], None]
MAX_DRIFT_KNOTS = 16  # the DVL scale's drift: each knot costs the batch solve a linearisation


@dataclass(frozen=True)
class Odometry:
    """What dead reckoning says about the keyframes: DR poses, the odometry edges between
    consecutive ones, and `sigma_m(a, b)`, the DR horizontal sigma of keyframe b's position
    relative to keyframe a's, element by element (b not earlier than a; either may be one
    keyframe); the sigmas of what it measures absolutely (tilt, depth) and of its start; the
    survey's fixes on their keyframes; and what the batch solve carries as variables of its
    own (its heading error, the DVL's calibration)."""

    poses: np.ndarray  # (K, 4, 4)
    edges: tuple[Edge, ...]
    sigma_m: PairSigma
    absolute: Absolute
    batch: BatchModel | None = None
    start: StartPrior | None = None
    fixes: tuple[Fix, ...] = ()

    @classmethod
    def from_dead_reckoning(cls, dr: DeadReckoning, pings: np.ndarray, config: BathySlamConfig,
                            *, ping_time_s: np.ndarray | None = None, fixes=None) -> "Odometry":
        """`fixes` (`survey.FixData`) need the pings' times `ping_time_s`."""
        nav, graph = dr.config, config.graph
        poses = dr.poses[pings]
        edges = odometry_edges(poses, pings, dr.relative_covariance, graph)
        batch_edges = odometry_edges(
            poses, pings, partial(dr.relative_covariance, scale=not graph.calibration,
                                  heading=graph.heading_model == "none"), graph)
        tilt_rad, depth_m = dr.absolute_sigmas
        fixes = keyframe_fixes(fixes, dr.poses, ping_time_s, pings, dr.relative_horizontal_sigma)
        distances = dr.distance_m[pings]
        knots = (drift_knots(float(distances[-1] - distances[0]), graph.scale_drift_knot_m,
                             MAX_DRIFT_KNOTS) if graph.scale_drift_knot_m > 0 and len(pings) else ())
        heading = HeadingModel(start_rad=np.radians(nav.heading_bias_sigma_deg),
                               walk_rad2_per_m=np.radians(1.0) ** 2 * nav.heading_walk_deg2_per_km / 1e3,
                               white_rad=np.radians(nav.heading_white_deg))
        batch = BatchModel(covariances=tuple(e.covariance for e in batch_edges),
                           directions=track_directions(dr.poses, pings),
                           distances_m=distances - (distances[0] if len(pings) else 0.0),
                           calibration=CalibrationPrior(
                               scale=nav.dvl_scale_sigma,
                               misalignment_rad=np.radians(nav.dvl_misalignment_sigma_deg),
                               swath_scale=graph.swath_scale_sigma if len(fixes) >= 2 else 0.0,
                               knots_m=knots),
                           heading=heading, track=HeadingTrack.of(poses, distances),
                           deviation_rad=np.radians(nav.compass_deviation_sigma_deg))
        start = StartPrior(tilt_rad=np.radians(graph.prior_sigma_deg),
                           yaw_rad=np.radians(graph.prior_sigma_deg),
                           position_m=max(graph.prior_sigma_m, nav.initial_position_sigma_m))
        return cls(poses=poses, edges=tuple(edges),
                   sigma_m=lambda a, b: dr.relative_horizontal_sigma(pings[a], pings[b]),
                   absolute=Absolute(tilt_rad=tilt_rad, depth_m=depth_m), batch=batch, start=start,
                   fixes=fixes)


@dataclass(frozen=True)
class SlamResult:
    """What the core found: every scored pair's record, the solved graph and its factors,
    the feature maps (for evaluation) and the seconds spent per step."""

    loops: tuple[LoopRecord, ...]
    graph: GraphResult
    odometry: tuple[Edge, ...]
    absolute: Absolute  # the sigmas of the keyframes' tilt and depth factors (None: off)
    batch: BatchModel | None  # what the batch solve carried as variables of its own
    start: StartPrior  # the prior on keyframe 0
    fixes: tuple[Fix, ...]  # the fixes' factors
    loop_factors: tuple[Edge, ...]  # in the order of the records that are factors
    features: list[FeatureMaps]
    seconds: dict[str, float]  # features, search (candidates and Gamma), verification, graph
    windows: int
    estimates: tuple[tuple[int, np.ndarray], ...] = ()  # per window: (keyframes so far, the
    #   iSAM2 estimate of their poses then, float32 (n, 4, 4)): the SLAM as it ran, for replay

    def kept_factors(self) -> list[Edge]:
        return [e for e, k in zip(self.loop_factors, self.graph.kept) if k]


class SlamCore:
    """Detector, verifier (None: loops are proposed, not closed) and pose graph, fed the
    keyframes of one survey in order by `run`."""

    def __init__(self, *, detector: LoopDetector, verifier: LoopVerifier | None,
                 graph: PoseGraph, odometry: Odometry, window: int,
                 journal: WindowJournal | None = None, place: PlaceSearch | None = None) -> None:
        self.detector, self.verifier, self.graph, self.place = detector, verifier, graph, place
        self.odometry, self.window, self.journal = odometry, window, journal
        self.bound = RelativeSigma(odometry.sigma_m)
        self._dr_inv = np.linalg.inv(odometry.poses)  # once, not per window
        self._estimate = odometry.poses[:0]  # iSAM2's estimate after the last window
        self.seconds = {"features": 0.0, "search": 0.0, "verification": 0.0, "graph": 0.0}

    @classmethod
    def from_config(cls, config: BathySlamConfig, *, odometry: Odometry,
                    crop_of: Callable[[int], np.ndarray], close_loops: bool = True,
                    cache_folder: Path | None = None, detector: LoopDetector | None = None,
                    journal: WindowJournal | None = None) -> "SlamCore":
        """The stages as `config` sets them; `crop_of(k)` is keyframe k's full crop in its
        DR body frame, for verification (off when `close_loops` is False or in the config);
        `detector` replaces the PCSS one (anything with its interface); `journal` keeps
        each window's measurements, replayed instead of computed where it has them."""
        config = config.resolved()
        d = config.submaps.crop_half_size_m
        # PCSS scores only crops that can share ground in the estimate, unless the place
        # search looks at those it leaves (their records then carry Gamma too)
        reach = np.inf if config.pcss.place_search else overlap_reach_m(config.submaps)
        detector = detector or LoopDetector.from_config(
            config.pcss, half_size_m=d, window_pings=config.submaps.half_window_pings,
            cache_folder=cache_folder, reach_m=reach)
        verifier = (LoopVerifier.from_config(config.verification, half_size_m=d, crop_of=crop_of,
                                             pass_keyframes=keyframes_per_pass(config.submaps))
                    if close_loops and config.verification.enabled else None)
        place = (PlaceSearch.from_config(config.pcss, half_size_m=d) if config.pcss.place_search
                 else None)
        support = max(1, round(d / config.submaps.keyframe_spacing_m))  # crops share half
        return cls(detector=detector, verifier=verifier,
                   graph=PoseGraph.from_config(config.graph, support_keyframes=support,
                                               absolute=odometry.absolute, batch=odometry.batch,
                                               start=odometry.start, fixes=odometry.fixes),
                   odometry=odometry,
                   window=config.graph.window_keyframes, journal=journal, place=place)

    @contextmanager
    def _timed(self, step: str) -> Iterator[None]:
        start = time.perf_counter()
        yield
        self.seconds[step] += time.perf_counter() - start

    def run(self, keyframes: Sequence[Keyframe], pool: Executor | None = None, *,
            progress: Progress | None = None, feature_progress: Progress | None = None
            ) -> SlamResult:
        """Feature maps of all keyframes (in parallel), then the windows in survey order,
        then the graph's final solve; `progress(keyframes done, total)` after each window."""
        pool = pool or SerialExecutor()
        with self._timed("features"):
            features = self.detector.add_keyframes(keyframes, pool, feature_progress)
            if self.place is not None:
                self.place.add_keyframes([kf.points for kf in keyframes])
        pings = np.array([kf.ping for kf in keyframes], dtype=np.int64)
        records: list[LoopRecord] = []
        factors: list[int] = []  # record index of each loop factor, in graph order
        n, windows = len(keyframes), 0
        estimates = []
        for start in range(0, n, self.window):
            stop = min(start + self.window, n)
            new = self._window(start, stop, pings, pool)
            estimates.append((stop, self._estimate.astype(np.float32)))
            factors += [len(records) + k for k, r in enumerate(new) if r.verdict == "accepted"]
            records += new
            windows += 1
            if progress is not None:
                progress(stop, n)
        with self._timed("graph"):
            result = self.graph.solve()
        limit, reach = self.graph.cfg.reject_weight, self.graph.support_keyframes
        for k, weight, kept, lone in zip(factors, result.loop_weights, result.kept, result.lone):
            records[k] = replace(records[k], weight=float(weight)) if kept else replace(
                records[k], weight=float(weight), verdict="dropped",
                reason=(f"graph: lone (no kept loop joins keyframes within {reach} of both its "
                        "ends)") if lone else
                f"graph: robust weight {weight:.3f} < {limit} (disagrees with the rest)")
        return SlamResult(loops=tuple(records), graph=result, odometry=self.odometry.edges,
                          absolute=self.graph.absolute, batch=self.graph.batch,
                          start=self.graph.start, fixes=self.graph.fixes,
                          loop_factors=tuple(self.graph.loops), features=features,
                          seconds={k: round(v, 3) for k, v in self.seconds.items()},
                          windows=windows, estimates=tuple(estimates))

    def _window(self, start: int, stop: int, pings: np.ndarray, pool: Executor
                ) -> list[LoopRecord]:
        """Keyframes start..stop-1: join the graph, search, score, verify, update."""
        P = self.odometry.poses
        with self._timed("graph"):
            for k in range(start, stop):
                self.graph.add_keyframe(P[k], self.odometry.edges[k - 1] if k else None)
        est = self._predicted(start, stop)
        xy = est[:, :2, 3]
        correction = est @ self._dr_inv[:stop]  # DR frame -> the estimate, per keyframe
        base = max(start - 1, 0)
        from_base = self.bound.from_keyframe(base, stop)
        dr = self.odometry.sigma_m
        with self._timed("search"):
            found, far = [], []  # (match, query, gate m): the detector's; past its gate
            queries = np.arange(start, stop)
            via_base = dr(np.full(len(queries), base), queries)  # each query's DR sigma from base
            for q, q_base in zip(queries.tolist(), via_base.tolist()):
                def relative(ids: np.ndarray, q: int = q, q_base: float = q_base) -> np.ndarray:
                    return np.minimum(dr(ids, q), q_base + from_base[ids])
                ids, gate = self.detector.candidates(q, xy, relative)
                found += [(int(i), q, float(g)) for i, g in zip(ids, gate)]
                if self.place is not None:
                    ids, gate = self.detector.beyond(q, xy, relative, sigmas=self.place.gate_sigmas,
                                                     limit=self.place.candidates)
                    far += [(int(i), q, float(g)) for i, g in zip(ids, gate)]
            pairs = np.array([f[:2] for f in found], dtype=np.int64).reshape(-1, 2)
        window = start // self.window
        outcome = self.journal.load(window, pairs) if self.journal is not None else None
        gates = {f[:2]: f[2] for f in far}
        if outcome is not None and any(tuple(p) not in gates
                                       for p in outcome.pairs[len(found):].tolist()):
            outcome = None  # a journal of other proposals
        if outcome is None:
            outcome = self._measure(found, far, pairs, pool, est=est, correction=correction)
            if self.journal is not None:
                self.journal.save(window, outcome)
        found = found + [(i, q, gates[i, q]) for i, q in outcome.pairs[len(found):].tolist()]
        sims, verified = outcome.similarities, outcome.verified
        records, n_gated = [], len(pairs)
        for k, ((i, q, gate), sim) in enumerate(zip(found, sims)):
            v, place = verified.get(k), outcome.place.get(k)
            if not self.detector.is_loop(sim) and place is None:
                verdict, reason = "no loop", f"Gamma {sim.gamma:.3f} <= {self.detector.cfg.score_threshold}"
            elif v is None:
                verdict, reason = "not verified", ("verification off" if self.verifier is None else
                                                   f"over verification.max_per_query for keyframe {q}")
            else:
                verdict, reason = ("accepted" if v.accepted else "rejected"), v.reason
                if v.accepted:
                    self.graph.add_loop(Edge(i, q, v.T, v.covariance))
                    self.bound.add_loop(i, q, float(np.sqrt(v.covariance[3, 3] + v.covariance[4, 4])))
            records.append(LoopRecord(
                query=q, match=i, query_ping=int(pings[q]), match_ping=int(pings[i]),
                similarity=sim, distance_m=float(np.linalg.norm(xy[i] - xy[q])),
                dr_distance_m=float(np.linalg.norm(P[i, :2, 3] - P[q, :2, 3])), gate_m=gate,
                verdict=verdict, reason=reason, verification=v,
                place_score=None if place is None else place.score, past_gate=k >= n_gated))
        with self._timed("graph"):
            self.graph.update()
            self._estimate = self.graph.estimate()
        return records

    def _measure(self, found: list[tuple[int, int, float]], far: list[tuple[int, int, float]],
                 pairs: np.ndarray, pool: Executor, *, est: np.ndarray, correction: np.ndarray
                 ) -> WindowOutcome:
        """Score the window's pairs, add the place search's proposals among those PCSS left
        and those `far` past the gate (scored by PCSS too, appended to the pairs), and verify
        both (the proposals from their place match), on the executor."""
        with self._timed("search"):
            sims = self.detector.score(pairs, pool, correction)
            is_loop = np.array([self.detector.is_loop(s) for s in sims], dtype=bool)
            place, extra = {}, []
            if self.place is not None:
                unseen = list(np.flatnonzero(~is_loop))
                proposed = self.place.propose([found[k] for k in unseen] + far,
                                              correction=correction)
                place = {int(unseen[c]): m for c, m in proposed.items() if c < len(unseen)}
                for c in sorted(c for c in proposed if c >= len(unseen)):
                    place[len(found) + len(extra)] = proposed[c]
                    extra.append(far[c - len(unseen)])
                if extra:
                    sims = sims + self.detector.score(
                        np.array([e[:2] for e in extra], dtype=np.int64), pool, correction)
        entries = found + extra
        loops = list(np.flatnonzero(is_loop))
        xy = est[:, :2, 3]
        used = [np.linalg.norm(xy[found[k][0]] - xy[found[k][1]]) / found[k][2] for k in loops]
        chosen = (self.verifier.select([found[k][1] for k in loops], [found[k][0] for k in loops],
                                       used)
                  if self.verifier is not None else [])
        chosen = [int(loops[c]) for c in chosen]
        seeded = sorted(place) if self.verifier is not None else []
        verified = {}
        if chosen or seeded:
            with self._timed("verification"):
                shifts = [found[k][2] - np.sqrt(2) * self.detector.half_size_m for k in chosen]
                shifts += [self.place.seed_shift_m for _ in seeded]
                seeds = [None] * len(chosen) + [self._seed(entries[k][:2], place[k], correction)
                                                 for k in seeded]
                out = self.verifier.verify([entries[k][:2] for k in chosen + seeded], poses=est,
                                           max_shift_m=shifts, seeds=seeds, pool=pool)
                verified = dict(zip(chosen + seeded, out))
        pairs = np.array([e[:2] for e in entries], dtype=np.int64).reshape(-1, 2)
        return WindowOutcome(pairs=pairs, similarities=list(sims), verified=verified, place=place)

    def _seed(self, pair: tuple[int, int], match: PlaceMatch, correction: np.ndarray
              ) -> np.ndarray:
        """The place match of keyframes (i, j), found on their DR crops, as the world
        transform that moves j's crop onto i's in the estimate's frame."""
        i, j = pair
        grids = self.place.scorer
        T = match.transform(grids.grid(i), grids.grid(j))
        return correction[i] @ T @ np.linalg.inv(correction[j])

    def _predicted(self, start: int, stop: int) -> np.ndarray:
        """Poses (stop, 4, 4) of keyframes 0..stop-1: the graph's estimate up to start, then
        odometry composed onto its last keyframe."""
        P = self.odometry.poses
        est = P[:1] if start == 0 else self._estimate
        base = max(start - 1, 0)
        return np.concatenate([est, est[base] @ self._dr_inv[base] @ P[len(est):stop]])

"""The SLAM core: keyframes in, loops searched where the current estimate puts them, iSAM2
updated as they arrive (docs/design.md: detection, verification, pose graph).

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
from pathlib import Path
from typing import Callable, Iterator, Sequence

import numpy as np

from bathyslam.absolute import Absolute, Fix, StartPrior
from bathyslam.candidates import Candidate, pairs_of
from bathyslam.compute import Executor, SerialExecutor
from bathyslam.batch import BatchModel
from bathyslam.config import BathySlamConfig, keyframes_per_pass
from bathyslam.graph import Edge, GraphResult, PoseGraph
from bathyslam.journal import WindowJournal
from bathyslam.loops import LoopRecord
from bathyslam.odometry import Odometry
from bathyslam.pcss.detector import LoopDetector
from bathyslam.pcss.features import FeatureMaps
from bathyslam.pcss.place import PlaceMatch, PlaceSearch
from bathyslam.registration import LoopVerifier, Request
from bathyslam.submaps import Keyframe, overlap_reach_m
from bathyslam.uncertainty import RelativeSigma
from bathyslam.window import Detector, Judge, Measured, Verifier

Progress = Callable[[int, int], None]


@dataclass(frozen=True)
class CoreSeconds:
    """Where the core's time went: feature maps, search (candidates and Gamma), verification
    and the graph (iSAM2 and the final solve)."""

    features: float
    search: float
    verification: float
    graph: float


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
    seconds: CoreSeconds
    windows: int
    estimates: tuple[tuple[int, np.ndarray], ...] = ()  # per window: (keyframes so far, the
    #   iSAM2 estimate of their poses then, float32 (n, 4, 4)): the SLAM as it ran, for replay

    def kept_factors(self) -> list[Edge]:
        return [e for e, k in zip(self.loop_factors, self.graph.kept) if k]


class SlamCore:
    """Detector, verifier (None: loops are proposed, not closed) and pose graph, fed the
    keyframes of one survey in order by `run`."""

    def __init__(self, *, detector: Detector, verifier: Verifier | None,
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
                    cache_folder: Path | None = None, detector: Detector | None = None,
                    journal: WindowJournal | None = None) -> "SlamCore":
        """The stages as `config` sets them; `crop_of(k)` is keyframe k's full crop in its
        DR body frame, for verification (off when `close_loops` is False or in the config);
        `detector` replaces the PCSS one (a `window.Detector`); `journal` keeps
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
        why = self.graph.drop_reasons(result)
        for k, weight, reason in zip(factors, result.loop_weights, why):
            records[k] = replace(records[k], weight=float(weight)) if reason is None else replace(
                records[k], weight=float(weight), verdict="dropped", reason=reason)
        return SlamResult(loops=tuple(records), graph=result, odometry=self.odometry.edges,
                          absolute=self.graph.absolute, batch=self.graph.batch,
                          start=self.graph.start, fixes=self.graph.fixes,
                          loop_factors=tuple(self.graph.loops), features=features,
                          seconds=CoreSeconds(**{k: round(v, 3) for k, v in self.seconds.items()}),
                          windows=windows, estimates=tuple(estimates))

    def _window(self, start: int, stop: int, pings: np.ndarray, pool: Executor
                ) -> list[LoopRecord]:
        """Keyframes start..stop-1 join the graph; then search, measure (or replay the
        journal), judge, and add the accepted loops."""
        est = self._joined(start, stop)
        found, far = self._search(start, stop, est[:, :2, 3])
        measured = self._measured(start // self.window, found, far, pool, est)
        judge = Judge(threshold=self.detector.threshold, verifying=self.verifier is not None,
                      pings=pings, xy=est[:, :2, 3], dr_xy=self.odometry.poses[:, :2, 3])
        records = [judge(m) for m in measured]
        self._close(records)
        return records

    def _measured(self, window: int, found: list[Candidate], far: list[Candidate],
                  pool: Executor, est: np.ndarray) -> list[Measured]:
        """The window's measurements: replayed from the journal where it has them, else
        measured (`_measure`) and journalled."""
        measured = self.journal.load(window, found, far) if self.journal is not None else None
        if measured is None:
            correction = est @ self._dr_inv[:len(est)]  # DR frame -> the estimate, per keyframe
            measured = self._measure(found, far, pool, est=est, correction=correction)
            if self.journal is not None:
                self.journal.save(window, measured)
        return measured

    def _close(self, records: list[LoopRecord]) -> None:
        """The accepted loops into the graph (and the gate's bound), then iSAM2's update."""
        with self._timed("graph"):
            for r in records:
                if r.verdict == "accepted":
                    v = r.verification
                    self.graph.add_loop(Edge(r.match, r.query, v.T, v.covariance))
                    self.bound.add_loop(r.match, r.query,
                                        float(np.sqrt(v.covariance[3, 3] + v.covariance[4, 4])))
            self.graph.update()
            self._estimate = self.graph.estimate()

    def _joined(self, start: int, stop: int) -> np.ndarray:
        """Keyframes start..stop-1 join the graph with their odometry; the poses (stop, 4, 4)
        the window searches from (`_predicted`)."""
        with self._timed("graph"):
            for k in range(start, stop):
                self.graph.add_keyframe(self.odometry.poses[k],
                                        self.odometry.edges[k - 1] if k else None)
        return self._predicted(start, stop)

    def _search(self, start: int, stop: int, xy: np.ndarray
                ) -> tuple[list[Candidate], list[Candidate]]:
        """The window's candidates: those the detector's gate admits around each query's
        plan position `xy`, and (with the place search) those just past it."""
        base = max(start - 1, 0)
        from_base = self.bound.from_keyframe(base, stop)
        dr = self.odometry.sigma_m
        found: list[Candidate] = []
        far: list[Candidate] = []
        with self._timed("search"):
            queries = np.arange(start, stop)
            via_base = dr(np.full(len(queries), base), queries)  # each query's DR sigma from base
            for q, q_base in zip(queries.tolist(), via_base.tolist()):
                def relative(ids: np.ndarray, q: int = q, q_base: float = q_base) -> np.ndarray:
                    return np.minimum(dr(ids, q), q_base + from_base[ids])
                ids, gate = self.detector.candidates(q, xy, relative)
                found += [Candidate(query=q, match=int(i), gate_m=float(g))
                          for i, g in zip(ids, gate)]
                if self.place is not None:
                    ids, gate = self.detector.beyond(q, xy, relative, sigmas=self.place.gate_sigmas,
                                                     limit=self.place.candidates)
                    far += [Candidate(query=q, match=int(i), gate_m=float(g), past_gate=True)
                            for i, g in zip(ids, gate)]
        return found, far

    def _measure(self, found: list[Candidate], far: list[Candidate], pool: Executor, *,
                 est: np.ndarray, correction: np.ndarray) -> list[Measured]:
        """Score the window's candidates, add the place search's proposals among those PCSS
        left and among `far` (scored by PCSS too, appended), and verify both (the proposals
        from their place match), on the executor."""
        with self._timed("search"):
            sims = self.detector.score(pairs_of(found), pool, correction)
            measured = [Measured(candidate=c, similarity=s) for c, s in zip(found, sims)]
            loops = [k for k, s in enumerate(sims) if s.gamma > self.detector.threshold]
            if self.place is not None:
                unseen = sorted(set(range(len(found))) - set(loops))
                proposed = self.place.propose([found[k] for k in unseen] + far,
                                              correction=correction)
                for c in sorted(proposed):
                    if c < len(unseen):
                        measured[unseen[c]] = replace(measured[unseen[c]], place=proposed[c])
                extra = [c for c in sorted(proposed) if c >= len(unseen)]
                if extra:
                    more = [far[c - len(unseen)] for c in extra]
                    sims = self.detector.score(pairs_of(more), pool, correction)
                    measured += [Measured(candidate=m, similarity=s, place=proposed[c])
                                 for m, s, c in zip(more, sims, extra)]
        if self.verifier is None:
            return measured
        xy = est[:, :2, 3]
        distances = [np.linalg.norm(xy[found[k].match] - xy[found[k].query]) for k in loops]
        chosen = [loops[c] for c in self.verifier.select([found[k] for k in loops], distances)]
        seeded = [k for k, m in enumerate(measured) if m.place is not None]
        if not chosen and not seeded:
            return measured
        with self._timed("verification"):
            reach = np.sqrt(2) * self.detector.half_size_m
            requests = [Request(match=found[k].match, query=found[k].query,
                                max_shift_m=found[k].gate_m - reach) for k in chosen]
            requests += [Request(match=measured[k].candidate.match,
                                 query=measured[k].candidate.query,
                                 max_shift_m=self.place.seed_shift_m,
                                 seed=self._seed(measured[k].candidate.pair, measured[k].place,
                                                 correction)) for k in seeded]
            out = self.verifier.verify(requests, poses=est, pool=pool)
        for k, v in zip(chosen + seeded, out):
            measured[k] = replace(measured[k], verification=v)
        return measured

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

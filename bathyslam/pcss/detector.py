"""Keyframe database and loop detection (paper III-D, plus candidate gating and retrieval).

Detection runs in three steps so the expensive ones spread over `compute.executor`:
1. feature maps once per keyframe (cached in memory and, with a cache folder, on disk keyed
   by a hash of the points and the feature settings), in parallel;
2. candidates per keyframe, in survey order: earlier keyframes outside the recent window,
   gated by DR distance against the DR uncertainty and, with retrieval, cut to the top k
   (`position`: the k that use the least of their gate, i.e. the most plausible revisits in
   the DR frame; `descriptor`: the k nearest in a KD-tree of map quantiles). Cheap and serial;
3. the exact Gamma of every candidate pair, in blocks, in parallel; a loop if Gamma > gamma.
Blocks are scored by one function wherever they run, so every executor gives the serial result.
"""

from __future__ import annotations

import hashlib
import logging
import operator
import uuid
import zipfile
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Callable, Hashable, Mapping, Sequence

import numpy as np
from scipy.spatial import cKDTree

from bathyslam.compute import Recent, SerialExecutor
from bathyslam.config import PcssConfig
from bathyslam.outputs import atomic_path
from bathyslam.pcss.features import FeatureMaps, feature_maps
from bathyslam.pcss.nearest import NearestCells, PlanCells, nearest_cells, nearest_index
from bathyslam.pcss.similarity import (Similarity, all_pairs_similarity, nearest_similarity,
                                       sort_map)
from bathyslam.submaps import Keyframe

log = logging.getLogger(__name__)

DESCRIPTOR_QUANTILES = (0.1, 0.25, 0.5, 0.75, 0.9)
PAIRS_PER_BLOCK = 64  # at most; a window's few dozen pairs still make 2 blocks a worker
Progress = Callable[[int, int], None]


@dataclass(frozen=True)
class ScoredPair:
    """One scored candidate: keyframe ids (query later than match), Gamma and the six S."""

    query: int
    match: int
    similarity: Similarity
    dr_distance_m: float
    is_loop: bool


def descriptor(maps: np.ndarray) -> np.ndarray:
    """Fixed-length summary of a keyframe: quantiles of each map (variances in log)."""
    m = maps.copy()
    m[:, 1::2] = np.log(np.maximum(m[:, 1::2], 1e-300))
    return np.quantile(m, DESCRIPTOR_QUANTILES, axis=0).T.ravel()


def _maps_and_cells(cache: "FeatureCache", search: str | None, points: np.ndarray
                    ) -> tuple[np.ndarray, PlanCells | NearestCells | None]:
    """A keyframe's (n, 6) maps and, for the nearest pairing, its search's cells; the points
    stay where they are (sent back, they were a second copy of every keyframe's, 614 MB at
    3,123 keyframes of 8,192 points)."""
    return cache(points).maps, None if search is None else nearest_cells(points, search)


class FeatureCache:
    """Feature maps per keyframe, computed once; persisted under `folder` when given."""

    def __init__(self, cfg: PcssConfig, folder: Path | None = None) -> None:
        self.cfg, self.folder = cfg, folder
        if folder is not None:
            folder.mkdir(parents=True, exist_ok=True)

    def key(self, points: np.ndarray) -> str:
        h = hashlib.sha1(np.ascontiguousarray(points).tobytes())
        h.update(f"{self.cfg.neighbours}:{self.cfg.curvature}:v3".encode())
        return h.hexdigest()

    def __call__(self, points: np.ndarray) -> FeatureMaps:
        path = self.folder / f"{self.key(points)}.npz" if self.folder is not None else None
        if path is not None and path.exists():
            maps = self._load(path, len(points))
            if maps is not None:
                return FeatureMaps(points=points, maps=maps)
            log.warning("%s: damaged feature cache entry; computing it again", path)
        fm = feature_maps(points, self.cfg)
        if path is not None:
            with atomic_path(path) as tmp:  # a unique temporary name: writers never collide
                np.savez(tmp, maps=fm.maps, digest=np.array(_digest(fm.maps)))
        return fm

    @staticmethod
    def _load(path: Path, n: int) -> np.ndarray | None:
        """The cached maps if the entry is whole (shape, dtype and checksum), else None."""
        try:
            with np.load(path, allow_pickle=False) as entry:
                maps, digest = entry["maps"], str(entry["digest"])
        except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile):
            return None
        if maps.shape != (n, 6) or maps.dtype != np.float64 or digest != _digest(maps):
            return None
        return maps


def _digest(maps: np.ndarray) -> str:
    return hashlib.sha1(np.ascontiguousarray(maps).tobytes()).hexdigest()


class DescriptorIndex:
    """KD-tree over keyframe descriptors for top-k retrieval, rebuilt as it grows by 25 %
    (so the cost per query stays logarithmic); entries added since the last rebuild are
    ranked exactly."""

    def __init__(self) -> None:
        self.descriptors: list[np.ndarray] = []
        self._tree: cKDTree | None = None
        self._indexed = 0
        self._scale: np.ndarray | None = None

    def add(self, desc: np.ndarray) -> None:
        self.descriptors.append(desc)

    def query(self, desc: np.ndarray, eligible: np.ndarray, k: int) -> np.ndarray:
        """The k eligible entries whose descriptors are nearest to `desc`, nearest first."""
        if len(eligible) <= k:
            return eligible
        n = len(self.descriptors)
        if self._tree is None or n > 1.25 * self._indexed + 16:
            table = np.array(self.descriptors)
            self._scale = table.std(axis=0) + 1e-12
            self._tree = cKDTree(table / self._scale)
            self._indexed = n
        allowed = np.zeros(n, dtype=bool)
        allowed[eligible] = True
        q = desc / self._scale
        found: list[int] = []
        want = min(4 * k, self._indexed)
        while want:
            _, idx = self._tree.query(q, k=want)
            found = [int(i) for i in np.atleast_1d(idx) if i < self._indexed and allowed[i]]
            if len(found) >= k or want >= self._indexed:
                break
            want = min(4 * want, self._indexed)
        tail = np.arange(self._indexed, n)
        found += [int(i) for i in tail[allowed[tail]]]
        if not found:
            return eligible[:0]
        dist = np.linalg.norm(np.array([self.descriptors[i] for i in found]) / self._scale - q,
                              axis=1)
        return np.array(found)[np.argsort(dist, kind="stable")[:k]]


# this process's last nearest-pairing indices, by the name of their keyframe's features: a
# keyframe is scored in many blocks (its window's and later revisits'); an index from the
# cells its block carries costs little to make, but its KD-tree (where depth decides) does
_INDICES = Recent(256)


class PairScorer:
    """Gamma of keyframe pairs from their feature maps; what a keyframe needs for scoring
    (a nearest-pairing index in its own frame, sorted maps for `all_pairs`) is built on first
    use, once: in this process, across scorers, where `key` names the features (a name
    unique to them, as `score_pairs`'s `shared_as`). `transform` (keyframe id -> 4x4) moves
    a keyframe's points before the `nearest` pairing (the maps are invariant to rigid
    motion, so they stay)."""

    def __init__(self, features: Mapping[int, FeatureMaps] | Sequence[FeatureMaps],
                 cfg: PcssConfig, transform: Mapping[int, np.ndarray] | None = None, *,
                 key: Hashable | None = None) -> None:
        self.features, self.cfg, self.transform, self.key = features, cfg, transform, key
        self._prepared: dict[int, object] = {}

    def _prepare(self, k: int):
        if k not in self._prepared:
            fm = self.features[k]
            if self.cfg.pairing == "all_pairs":
                self._prepared[k] = [sort_map(c, self.cfg.epsilon) for c in fm.maps.T]
            else:
                make = partial(nearest_index, fm.points, self.cfg.nearest_search, fm.cells)
                self._prepared[k] = make() if self.key is None else _INDICES.get(
                    (self.key, k, self.cfg.nearest_search), make)
        return self._prepared[k]

    def score(self, i: int, j: int) -> Similarity:
        """Gamma and per-map S of keyframes i and j with the configured pairing."""
        a, b = self._prepare(i), self._prepare(j)
        if self.cfg.pairing == "all_pairs":
            S = all_pairs_similarity(a, b, self.cfg.epsilon)
        else:
            b_to_a = None if self.transform is None else \
                np.linalg.inv(self.transform[i]) @ self.transform[j]
            S = nearest_similarity(self.features[i], self.features[j], a, b, self.cfg.epsilon,
                                   b_to_a=b_to_a)
        return Similarity(gamma=float(S.sum()), S=S)


@dataclass(frozen=True)
class ScoreBlock:
    """A unit of parallel work: some pairs and the feature maps (and transforms) they use;
    `key` names the features for the workers' index caches."""

    pairs: np.ndarray  # (n, 2) keyframe ids
    features: dict[int, FeatureMaps]
    transform: dict[int, np.ndarray] | None = None
    key: Hashable | None = None


def score_block(block: ScoreBlock, cfg: PcssConfig) -> np.ndarray:
    """The six S (n, 6) of each pair of a block."""
    scorer = PairScorer(block.features, cfg, block.transform, key=block.key)
    return np.array([scorer.score(int(i), int(j)).S for i, j in block.pairs]).reshape(-1, 6)


def score_pairs(pairs: np.ndarray, features: Sequence[FeatureMaps], cfg: PcssConfig, pool,
                progress: Progress | None = None, *, transform: np.ndarray | None = None,
                per_block: int = PAIRS_PER_BLOCK, shared_as: str | None = None) -> np.ndarray:
    """The six S (n, 6) of keyframe pairs (n, 2), scored in blocks by `pool` (any executor);
    `transform` (keyframes, 4, 4) moves each keyframe's points first (another frame). With
    `shared_as` (a name unique to these features), each keyframe's maps go to the executor's
    shared data under it: a cluster receives them once, not with every block, and a local
    pool's workers, which hold `features`, find them there (which `features` must not change
    after). There are
    at least two blocks per worker where there are pairs enough: a window's few dozen pairs
    in one block kept one worker busy and the other idle (2 workers, windows of 30-64
    pairs: 10.1 ms a pair in one block, 5.8 in four, 6.3 in sixteen)."""
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    per_block = max(1, min(per_block, -(-len(pairs) // (2 * pool.workers))))

    held = None if shared_as is None else pool.hold(features)

    def maps(k: int):
        return features[k] if held is None else pool.shared((shared_as, k),
                                                            partial(operator.getitem, held, k))
    blocks = []
    for start in range(0, len(pairs), per_block):
        part = pairs[start:start + per_block]
        ids = [int(k) for k in np.unique(part)]
        blocks.append(ScoreBlock(part, {k: maps(k) for k in ids},
                                 None if transform is None else {k: transform[k] for k in ids},
                                 key=shared_as))
    if not blocks:
        return np.zeros((0, 6))
    done = [0]

    def step(k: int, n: int) -> None:
        done[0] += len(blocks[k - 1].pairs)
        if progress is not None:
            progress(done[0], len(pairs))

    return np.concatenate(pool.map(partial(score_block, cfg=cfg), blocks, progress=step))


class CandidateSearch:
    """Which earlier keyframes a keyframe is scored against (step 2 above), in whatever
    frame the caller places them: the SLAM core's current estimate, or DR. With `reach_m`,
    only keyframes within that distance of the query in that frame: the nearest pairing
    compares the two crops where the frame puts them, and crops that share no ground there
    have nothing to compare."""

    def __init__(self, pings: np.ndarray, features: Sequence[FeatureMaps], cfg: PcssConfig,
                 half_size_m: float, window_pings: int = 0, *, reach_m: float = np.inf) -> None:
        if cfg.retrieval_top_k == "auto":
            raise ValueError("pcss.retrieval_top_k is auto: pass BathySlamConfig.resolved().pcss")
        self.cfg, self.half_size_m, self.window_pings = cfg, half_size_m, window_pings
        self.reach_m = reach_m
        self.pings = np.asarray(pings, dtype=np.int64)
        self.index = DescriptorIndex()
        self.features = features

    def eligible(self, q: int, xy: np.ndarray, sigma_m: Callable[[np.ndarray], np.ndarray]
                 ) -> tuple[np.ndarray, np.ndarray]:
        """Earlier keyframes outside the recent window that pass the distance gate (a
        distance between positions `xy` within sqrt(2) d, crops that can share ground, plus
        `gate_sigmas` sigmas of their relative position, `sigma_m(ids)`), and the gate of
        each."""
        ids = self._earlier(q)
        gate = np.sqrt(2) * self.half_size_m + self.cfg.gate_sigmas * sigma_m(ids)
        if not self.cfg.gating:
            return ids, gate
        keep = np.linalg.norm(xy[ids] - xy[q], axis=1) <= gate
        return ids[keep], gate[keep]

    def beyond(self, q: int, xy: np.ndarray, sigma_m: Callable[[np.ndarray], np.ndarray], *,
               sigmas: float, limit: int) -> tuple[np.ndarray, np.ndarray]:
        """Keyframes past the gate but within `sigmas` sigmas (a wider gate, for revisits the
        DR sigma understates), the `limit` that use least of that gate, and their gates."""
        if not self.cfg.gating or sigmas <= self.cfg.gate_sigmas or limit == 0:
            return np.zeros(0, dtype=np.int64), np.zeros(0)
        ids = self._earlier(q)
        sigma, reach = sigma_m(ids), np.sqrt(2) * self.half_size_m
        dist = np.linalg.norm(xy[ids] - xy[q], axis=1)
        gate = reach + sigmas * sigma
        out = (dist > reach + self.cfg.gate_sigmas * sigma) & (dist <= gate)
        ids, gate, used = ids[out], gate[out], dist[out] / gate[out]
        keep = np.sort(np.argsort(used, kind="stable")[:limit])
        return ids[keep], gate[keep]

    def _earlier(self, q: int) -> np.ndarray:
        """Keyframes before q outside the recent window. Keyframes whose +-`window_pings`
        submaps share pings with the query's never are, whatever `exclude_recent_pings`
        says: they would match themselves."""
        gap = recent_gap_pings(self.cfg, self.window_pings)
        return np.flatnonzero(self.pings[q] - self.pings[:q] >= gap)

    def __call__(self, q: int, xy: np.ndarray, sigma_m: Callable[[np.ndarray], np.ndarray]
                 ) -> tuple[np.ndarray, np.ndarray]:
        """The candidates of keyframe q and their gates; call in survey order (the
        descriptor index grows). `position` retrieval keeps the k that use the least of
        their gate; of the k, those past `reach_m` are left out afterwards (the budget is
        not refilled: it stays the one the caps were chosen for)."""
        ids, gate = self._retrieved(q, xy, sigma_m)
        if np.isfinite(self.reach_m):
            near = np.linalg.norm(xy[ids] - xy[q], axis=1) <= self.reach_m
            ids, gate = ids[near], gate[near]
        return ids, gate

    def _retrieved(self, q: int, xy: np.ndarray, sigma_m: Callable[[np.ndarray], np.ndarray]
                   ) -> tuple[np.ndarray, np.ndarray]:
        cfg, k = self.cfg, self.cfg.retrieval_top_k
        ids, gate = self.eligible(q, xy, sigma_m)
        if cfg.retrieval == "descriptor":
            self.index.add(descriptor(self.features[q].maps))
            if k:
                top = self.index.query(self.index.descriptors[q], ids, k)
                return top, gate[np.searchsorted(ids, top)]
        elif cfg.retrieval == "position" and k and len(ids) > k:
            used = np.linalg.norm(xy[ids] - xy[q], axis=1) / gate
            keep = np.sort(np.argsort(used, kind="stable")[:k])
            return ids[keep], gate[keep]
        return ids, gate


def recent_gap_pings(cfg: PcssConfig, window_pings: int) -> int:
    """Pings between a keyframe and the nearest earlier one it may be scored against."""
    return max(cfg.exclude_recent_pings, 2 * window_pings + 1)


class LoopDetector:
    """The PCSS detector as the SLAM core uses it: feature maps of every keyframe computed
    once (in parallel, optionally cached on disk), then per keyframe in survey order the
    gated candidates around its position and the exact Gamma of those pairs. With the
    `nearest` pairing, candidates are also within `reach_m` (the farthest apart two crops
    can be and still share ground) in the frame the search uses."""

    def __init__(self, cfg: PcssConfig, *, half_size_m: float, window_pings: int = 0,
                 cache_folder: Path | None = None, reach_m: float = np.inf) -> None:
        self.cfg, self.half_size_m, self.window_pings = cfg, half_size_m, window_pings
        self.reach_m = reach_m if cfg.pairing == "nearest" else np.inf
        self.cache = FeatureCache(cfg, cache_folder)
        self.features: list[FeatureMaps] = []
        self._search: CandidateSearch | None = None
        self._key: str | None = None

    @classmethod
    def from_config(cls, cfg: PcssConfig, *, half_size_m: float, window_pings: int = 0,
                    cache_folder: Path | None = None, reach_m: float = np.inf) -> "LoopDetector":
        return cls(cfg, half_size_m=half_size_m, window_pings=window_pings,
                   cache_folder=cache_folder, reach_m=reach_m)

    def add_keyframes(self, keyframes: Sequence[Keyframe], pool=None,
                      progress: Progress | None = None) -> list[FeatureMaps]:
        """Feature maps of every keyframe, on `pool`; starts a new candidate search."""
        pool = pool or SerialExecutor()
        search = self.cfg.nearest_search if self.cfg.pairing == "nearest" else None
        made = pool.map(partial(_maps_and_cells, self.cache, search),
                        [kf.points for kf in keyframes], progress=progress)
        self.features = [FeatureMaps(points=kf.points, maps=maps, cells=cells)
                         for kf, (maps, cells) in zip(keyframes, made)]
        self._key = uuid.uuid4().hex  # names these maps among the executor's shared data
        self._search = CandidateSearch(np.array([kf.ping for kf in keyframes]), self.features,
                                       self.cfg, self.half_size_m, self.window_pings,
                                       reach_m=self.reach_m)
        return self.features

    def candidates(self, q: int, xy: np.ndarray, sigma_m: Callable[[np.ndarray], np.ndarray]
                   ) -> tuple[np.ndarray, np.ndarray]:
        """Earlier keyframes to score keyframe q against, and their gates (m)."""
        return self._search(q, xy, sigma_m)

    def beyond(self, q: int, xy: np.ndarray, sigma_m: Callable[[np.ndarray], np.ndarray], *,
               sigmas: float, limit: int) -> tuple[np.ndarray, np.ndarray]:
        """Keyframes past the gate, within `sigmas` sigmas: `CandidateSearch.beyond`."""
        return self._search.beyond(q, xy, sigma_m, sigmas=sigmas, limit=limit)

    def score(self, pairs: np.ndarray, pool=None, transform: np.ndarray | None = None,
              progress: Progress | None = None) -> list[Similarity]:
        """Gamma and the six S of keyframe pairs (n, 2), with each keyframe's points moved by
        `transform` (keyframes, 4, 4) into the frame the search used."""
        S = score_pairs(pairs, self.features, self.cfg, pool or SerialExecutor(), progress,
                        transform=transform, shared_as=self._key)
        return [Similarity(gamma=float(s.sum()), S=s) for s in S]

    @property
    def threshold(self) -> float:
        """A pair is a loop when its Gamma passes this."""
        return self.cfg.score_threshold


def detect(keyframes: list[Keyframe], features: Sequence[FeatureMaps], cfg: PcssConfig,
           gate_sigma_m: Callable[[np.ndarray, int], np.ndarray], half_size_m: float, *,
           window_pings: int = 0, pool=None, progress: Progress | None = None
           ) -> list[ScoredPair]:
    """The detector over every keyframe in one fixed frame, the DR one (the paper's
    protocol and the benchmark's; the SLAM core searches in its current estimate instead);
    `gate_sigma_m(ids, q)` is the DR sigma of keyframe q relative to `ids`."""
    xy = np.array([kf.position[:2] for kf in keyframes]).reshape(-1, 2)
    search = CandidateSearch(np.array([kf.ping for kf in keyframes]), features, cfg,
                             half_size_m, window_pings)
    pairs = [(int(i), q) for q in range(len(keyframes))
             for i in search(q, xy, partial(gate_sigma_m, q=q))[0]]
    S = score_pairs(np.array(pairs).reshape(-1, 2), features, cfg, pool or SerialExecutor(),
                    progress)
    out = []
    for (i, q), s in zip(pairs, S):
        sim = Similarity(gamma=float(s.sum()), S=s)
        out.append(ScoredPair(query=q, match=i, similarity=sim,
                              dr_distance_m=float(np.linalg.norm(xy[i] - xy[q])),
                              is_loop=sim.gamma > cfg.score_threshold))
    return out

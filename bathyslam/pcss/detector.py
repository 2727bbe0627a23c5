"""Keyframe database and loop detection (paper III-D, plus candidate gating and retrieval).

Features are computed once per keyframe (cached in memory and, with a cache folder, on disk
keyed by a hash of the points and the feature settings). For each new keyframe the
candidates are the earlier keyframes outside `exclude_recent_pings`, optionally gated by DR
distance against the DR uncertainty, optionally narrowed to the top-k of a descriptor index
(quantiles of the six maps in a KD-tree, rebuilt as the database grows), then scored
exactly; a pair is a loop if Gamma > gamma.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
from scipy.spatial import cKDTree

from bathyslam.config import PcssConfig
from bathyslam.pcss.features import FeatureMaps, feature_maps
from bathyslam.pcss.similarity import (Similarity, SortedMap, all_pairs_similarity,
                                       nearest_similarity, sort_map)
from bathyslam.submaps import Keyframe

DESCRIPTOR_QUANTILES = (0.1, 0.25, 0.5, 0.75, 0.9)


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


class FeatureCache:
    """Feature maps per keyframe, computed once; persisted under `folder` when given."""

    def __init__(self, cfg: PcssConfig, folder: Path | None = None) -> None:
        self.cfg, self.folder = cfg, folder
        if folder is not None:
            folder.mkdir(parents=True, exist_ok=True)

    def key(self, points: np.ndarray) -> str:
        h = hashlib.sha1(np.ascontiguousarray(points).tobytes())
        h.update(f"{self.cfg.neighbours}:{self.cfg.curvature}:v1".encode())
        return h.hexdigest()

    def __call__(self, points: np.ndarray) -> FeatureMaps:
        path = self.folder / f"{self.key(points)}.npy" if self.folder is not None else None
        if path is not None and path.exists():
            try:
                maps = np.load(path)
                if maps.shape == (len(points), 6):
                    return FeatureMaps(points=points, maps=maps)
            except (OSError, ValueError):
                pass  # a damaged cache entry is recomputed
        fm = feature_maps(points, self.cfg)
        if path is not None:
            tmp = path.with_suffix(".tmp.npy")
            np.save(tmp, fm.maps)
            tmp.replace(path)
        return fm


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
        dist = np.linalg.norm(np.array([self.descriptors[i] for i in found]) / self._scale - q, axis=1)
        return np.array(found)[np.argsort(dist, kind="stable")[:k]]


class KeyframeDatabase:
    """Stored keyframes with what pair scoring needs, computed once per keyframe."""

    def __init__(self, cfg: PcssConfig) -> None:
        self.cfg = cfg
        self.keyframes: list[Keyframe] = []
        self.features: list[FeatureMaps] = []
        self.index = DescriptorIndex()
        self._trees: list[cKDTree] = []
        self._sorted: list[list[SortedMap]] = []

    def add(self, kf: Keyframe, fm: FeatureMaps) -> None:
        self.keyframes.append(kf)
        self.features.append(fm)
        if self.cfg.pairing == "nearest":
            self._trees.append(cKDTree(fm.points))
        else:
            self._sorted.append([sort_map(c, self.cfg.epsilon) for c in fm.maps.T])
        self.index.add(descriptor(fm.maps))

    def score(self, i: int, j: int) -> Similarity:
        """Gamma and per-map S of stored keyframes i and j with the configured pairing."""
        if self.cfg.pairing == "nearest":
            S = nearest_similarity(self.features[i], self.features[j], self._trees[i],
                                   self._trees[j], self.cfg.epsilon)
        else:
            S = all_pairs_similarity(self._sorted[i], self._sorted[j], self.cfg.epsilon)
        return Similarity(gamma=float(S.sum()), S=S)

    def retrieve(self, q: int, eligible: np.ndarray, k: int) -> np.ndarray:
        """The k eligible (earlier) keyframes whose descriptors are nearest to keyframe q's."""
        return self.index.query(self.index.descriptors[q], eligible, k)


def eligible_candidates(db: KeyframeDatabase, q: int,
                        gate_sigma_m: Callable[[np.ndarray, int], np.ndarray],
                        half_size_m: float, window_pings: int = 0) -> np.ndarray:
    """Earlier keyframes outside the recent window that pass the DR-distance gate: a DR
    distance within sqrt(2) d (crops that can share ground) plus `gate_sigmas` DR sigmas.
    Keyframes whose +-`window_pings` submaps share pings with the query's are never
    candidates, whatever `exclude_recent_pings` says: they would match themselves."""
    cfg = db.cfg
    kq = db.keyframes[q]
    pings = np.array([kf.ping for kf in db.keyframes[:q]], dtype=np.int64)
    ids = np.flatnonzero(kq.ping - pings >= max(cfg.exclude_recent_pings, 2 * window_pings + 1))
    if cfg.gating and ids.size:
        pos = np.array([db.keyframes[i].position[:2] for i in ids])
        dist = np.linalg.norm(pos - kq.position[:2], axis=1)
        limit = np.sqrt(2) * half_size_m + cfg.gate_sigmas * gate_sigma_m(ids, q)
        ids = ids[dist <= limit]
    return ids


def detect(keyframes: list[Keyframe], features: list[FeatureMaps],
           cfg: PcssConfig, gate_sigma_m: Callable[[np.ndarray, int], np.ndarray],
           half_size_m: float, window_pings: int = 0,
           progress: Callable[[int, int], None] | None = None
           ) -> tuple[KeyframeDatabase, list[ScoredPair]]:
    """Run the detector over keyframes in survey order; every scored pair is returned."""
    db = KeyframeDatabase(cfg)
    pairs: list[ScoredPair] = []
    for q, kf in enumerate(keyframes):
        db.add(kf, features[q])
        ids = eligible_candidates(db, q, gate_sigma_m, half_size_m, window_pings)
        if cfg.retrieval_top_k:
            ids = db.retrieve(q, ids, cfg.retrieval_top_k)
        for i in ids:
            sim = db.score(int(i), q)
            dist = float(np.linalg.norm(keyframes[int(i)].position[:2] - kf.position[:2]))
            pairs.append(ScoredPair(query=q, match=int(i), similarity=sim, dr_distance_m=dist,
                                    is_loop=sim.gamma > cfg.score_threshold))
        if progress is not None:
            progress(q + 1, len(keyframes))
    return db, pairs

"""Loop verification (docs/design.md, Verification): register two keyframes' full crops, accept
or reject the loop, and give the loop factor's relative pose and 6x6 covariance.

Coarse: a masked normalised cross-correlation of the two crops' height grids finds the
horizontal offset dead reckoning got wrong (tens of metres at a crossing, beyond any ICP's
basin); crops that share too few voxels there are rejected before ICP, which spends most of
its time on them. Fine: GICP (small_gicp, the measured default), open3d GICP or kiss-icp from
there.
Checks and covariance come from one point-to-plane model of the final alignment, whatever
the back end: overlap, residual RMS, the information matrix and its weak directions (a flat
seabed leaves x, y and yaw unobservable), which are inflated instead of trusted.
"""

from __future__ import annotations

import operator
import time
import uuid
from dataclasses import dataclass
from functools import partial
from typing import Callable, Hashable, Sequence

import numpy as np
from scipy import fft as sp_fft

from bathyslam.candidates import Candidate
from bathyslam.compute import Recent
from bathyslam.config import VerificationConfig
from bathyslam.extras import require
from bathyslam.geometry import extent, height_grid, transform


_NORMAL_NEIGHBOURS = 10


@dataclass(frozen=True, kw_only=True)
class Verification:
    """Outcome of registering keyframe j (source) onto keyframe i (target)."""

    accepted: bool
    reason: str  # "accepted" or why not
    T: np.ndarray  # (4, 4) measured T_i^-1 T_j (the DR guess if registration never ran)
    covariance: np.ndarray  # (6, 6) [rot, trans] in frame j, degenerate directions inflated
    overlap: float  # voxel intersection over the smaller cloud, after alignment
    fitness: float  # share of source points with a target point within the final distance
    rmse_m: float  # point-to-plane RMS over those correspondences
    correction_m: float  # horizontal distance between the measured and the DR translation
    degenerate: int  # number of inflated directions
    seconds: float


@dataclass(frozen=True)
class Request:
    """A loop to register: keyframe `query`'s crop onto keyframe `match`'s, the coarse step
    searching `max_shift_m` around where the estimate puts it, or, with `seed` (a world
    transform: a place match), around where the seed moves it."""

    match: int
    query: int
    max_shift_m: float
    seed: np.ndarray | None = None


@dataclass(frozen=True)
class Alignment:
    """The point-to-plane model of an alignment: fit quality and information matrix."""

    fitness: float
    rmse_m: float
    overlap: float
    information: np.ndarray  # (6, 6) [rot, trans], centred at `centroid`, rotation unscaled
    centroid: np.ndarray  # (3,) source-frame point the information is expressed at
    radius_m: float  # RMS distance of the source points from the centroid


def overlapping(ref_shape: tuple[int, int], mov_shape: tuple[int, int],
                lags: tuple[tuple[int, int], tuple[int, int]] | None = None
                ) -> list[tuple[int, int]]:
    """The shifts of `lags` ((lo, hi) per axis; None: all) at which grids of these shapes
    can overlap (a range with lo > hi where none does)."""
    reach = [(-(b - 1), a - 1) for a, b in zip(ref_shape, mov_shape)]
    return reach if lags is None else [(max(lo, r0), min(hi, r1))
                                       for (lo, hi), (r0, r1) in zip(lags, reach)]


def ncc_terms(n: np.ndarray, sf: np.ndarray, sg: np.ndarray, sff: np.ndarray, sgg: np.ndarray,
              sfg: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """From the sums over each overlap (its count n, of f, g, f^2, g^2 and f g): the
    co-moment, the root of the product of the two moments (the NCC is their ratio), and the
    count kept at least 1 (a divisor)."""
    safe = np.maximum(n, 1.0)
    var_f = np.maximum(sff - sf * sf / safe, 0.0)
    var_g = np.maximum(sgg - sg * sg / safe, 0.0)
    return sfg - sf * sg / safe, np.sqrt(var_f * var_g), safe


def masked_ncc(ref: np.ndarray, ref_mask: np.ndarray, mov: np.ndarray, mov_mask: np.ndarray,
               lags: tuple[tuple[int, int], tuple[int, int]] | None = None
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Normalised cross-correlation of two masked grids (shapes may differ) for every integer
    shift t in `lags` ((lo, hi) per axis, inclusive; None: every shift that overlaps), where
    `mov` moved by t puts its cell v on `ref`'s cell v + t.

    Element [k, l] is the NCC over the cells both cover at t = (lo0 + k, lo1 + l), with its
    overlap count and the mean difference ref - mov there (Padfield's masked NCC, all sums as
    FFT correlations). Six forward and six inverse real FFTs of the least size whose circular
    correlation equals the linear one at every shift asked for.
    """
    lags = overlapping(ref.shape, mov.shape, lags)
    if any(lo > hi for lo, hi in lags):
        return np.zeros((0, 0)), np.zeros((0, 0)), np.zeros((0, 0))
    size = [sp_fft.next_fast_len(max(a - lo, hi + b), real=True)
            for a, b, (lo, hi) in zip(ref.shape, mov.shape, lags)]
    rows, cols = (np.arange(lo, hi + 1) % N for N, (lo, hi) in zip(size, lags))

    def spectrum(a: np.ndarray) -> np.ndarray:
        return sp_fft.rfft2(a, s=size)

    def xcorr(fa: np.ndarray, fb: np.ndarray) -> np.ndarray:  # sum_x a[x] b[x - shift]
        return sp_fft.irfft2(fa * np.conj(fb), s=size)[np.ix_(rows, cols)]

    f, g = ref * ref_mask, mov * mov_mask
    F_m, F_f, F_ff = spectrum(ref_mask), spectrum(f), spectrum(f * f)
    G_m, G_g, G_gg = spectrum(mov_mask), spectrum(g), spectrum(g * g)
    n = np.round(xcorr(F_m, G_m))
    sf, sg = xcorr(F_f, G_m), xcorr(F_m, G_g)
    sff, sgg, sfg = xcorr(F_ff, G_m), xcorr(F_m, G_gg), xcorr(F_f, G_g)
    cov, den, safe = ncc_terms(n, sf, sg, sff, sgg, sfg)
    ncc = np.where(den > 1e-12 * np.maximum(sff, 1.0), cov / np.maximum(den, 1e-300), 0.0)
    return ncc, n, (sf - sg) / safe


def coarse_offset(target: np.ndarray, source: np.ndarray, cell_m: float, max_shift_m: float,
                  min_overlap: float) -> tuple[np.ndarray, float] | None:
    """World translation (3,) that best overlays `source` on `target` by height-grid NCC,
    searching horizontal shifts up to `max_shift_m`, and its NCC; None when no shift
    overlaps enough. Each cloud is gridded over its own extent, on one lattice, so a wide
    shift bound costs FFTs of the two crops' size, not of their union plus the bound."""
    box_t, box_s = extent(target[:, :2]), extent(source[:, :2])
    lo = np.minimum(box_t[0], box_s[0])

    def grid(points: np.ndarray, box: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        first = np.floor((box[0] - lo) / cell_m).astype(np.int64)
        last = np.floor((box[1] - lo) / cell_m).astype(np.int64)
        return (*height_grid(points, lo, cell_m, tuple(int(v) for v in last - first + 1), first),
                first)

    ref, ref_mask, first_ref = grid(target, box_t)
    mov, mov_mask, first_mov = grid(source, box_s)
    bound = int(max(np.floor(max_shift_m / cell_m), 0))
    offset = first_mov - first_ref  # a world shift s is the grids' shift s + offset
    lags = overlapping(ref.shape, mov.shape, [(int(o) - bound, int(o) + bound) for o in offset])
    ncc, n, dz = masked_ncc(ref, ref_mask, mov, mov_mask, lags=lags)
    if not ncc.size:
        return None
    sx, sy = np.meshgrid(np.arange(lags[0][0], lags[0][1] + 1) - offset[0],
                         np.arange(lags[1][0], lags[1][1] + 1) - offset[1], indexing="ij")
    need = min_overlap * min(ref_mask.sum(), mov_mask.sum())
    valid = (np.hypot(sx, sy) * cell_m <= max_shift_m) & (n >= need)
    if not valid.any():
        return None
    k = np.argmax(np.where(valid, ncc, -np.inf))
    return np.array([sx.flat[k] * cell_m, sy.flat[k] * cell_m, dz.flat[k]]), float(ncc.flat[k])


@dataclass(frozen=True)
class Cloud:
    """A down-sampled cloud with normals and GICP covariances (small_gicp), and its tree."""

    points: np.ndarray  # (N, 3)
    normals: np.ndarray  # (N, 3)
    native: object  # small_gicp.PointCloud
    tree: object  # small_gicp.KdTree


def prepare(points: np.ndarray, voxel_m: float, threads: int) -> Cloud:
    """Voxel down-sampling plus normal and covariance estimation (10 neighbours)."""
    import small_gicp

    pc, tree = small_gicp.preprocess_points(points, voxel_m, _NORMAL_NEIGHBOURS, threads)
    return Cloud(np.asarray(pc.points())[:, :3].copy(), np.asarray(pc.normals())[:, :3].copy(),
                 pc, tree)


@dataclass(frozen=True)
class PlacedCrop:
    """A keyframe's full crop in its own body frame, the pose that places it in the frame
    loops are searched in, and `key`, which names its down-sampled clouds in this process's
    cache. In the body frame the clouds do not depend on the pose, so a keyframe is
    down-sampled once for all its pairs, whatever the estimate."""

    body: np.ndarray  # (n, 3)
    pose: np.ndarray  # (4, 4) body -> search frame
    key: Hashable

    @classmethod
    def from_world(cls, points: np.ndarray, pose: np.ndarray, key: Hashable | None = None
                   ) -> "PlacedCrop":
        """The crop of world `points` placed at `pose`; without a key, a key of its own."""
        return cls(transform(np.linalg.inv(pose), points), pose,
                   object() if key is None else key)

    def world(self) -> np.ndarray:
        return transform(self.pose, self.body)


# this process's last 32 clouds (16 keyframes at two voxel sizes; 3.7 MB a keyframe at d = 100 m):
# a window's pairs come back to the same keyframes, its queries' and their revisited passes'.
# 30 % survey, 2 workers: 1,711 clouds made with 16, 1,475 with 32, 1,494 with 64 (the two
# workers take pairs as they come, so each makes most keyframes once)
_CLOUDS = Recent(32)


def _cloud(crop: PlacedCrop, voxel_m: float, threads: int) -> Cloud:
    """`prepare` of a crop's body points, from the cache when its key has been seen."""
    return _CLOUDS.get((crop.key, voxel_m, threads),
                       partial(prepare, crop.body, voxel_m, threads))


def _voxels(a: np.ndarray, b: np.ndarray, voxel_m: float) -> tuple[np.ndarray, np.ndarray]:
    """The voxels two clouds occupy, each as a sorted array of one integer key per voxel
    (a row-wise np.unique of the voxel indices gave the same sets at several times the cost)."""
    ia, ib = (np.floor(c / voxel_m).astype(np.int64) for c in (a, b))
    ea, eb = extent(ia), extent(ib)
    lo = np.minimum(ea[0], eb[0])
    span = np.maximum(ea[1], eb[1]) - lo + 1
    return tuple(np.unique(((i[:, 0] - lo[0]) * span[1] + (i[:, 1] - lo[1])) * span[2]
                           + (i[:, 2] - lo[2])) for i in (ia, ib))


def voxel_overlap(a: np.ndarray, b: np.ndarray, voxel_m: float) -> float:
    """Voxels two clouds share over the voxels of the one that fills fewer."""
    va, vb = _voxels(a, b, voxel_m)
    return len(np.intersect1d(va, vb, assume_unique=True)) / max(min(len(va), len(vb)), 1)


def analyse_alignment(target: Cloud, source: np.ndarray, T: np.ndarray, max_distance_m: float,
                      overlap_voxel_m: float) -> Alignment:
    """Point-to-plane view of `source` aligned by T onto `target` (both down-sampled); each
    moved point's partner is its nearest target point within `max_distance_m`, from the
    target's own small_gicp tree (the same partners as a cKDTree built for it, in 40 % of
    the time).

    The Jacobian of residual n . (T exp(xi) p - q) w.r.t. the right perturbation xi = [w, v]
    is [(p - c) x n_s, n_s] with n_s the target normal in the source frame, taken about the
    source centroid c so rotation and translation decouple.
    """
    moved = transform(T, source)
    found, sq = target.tree.batch_nearest_neighbor_search(moved)
    ok = np.asarray(sq) < max_distance_m ** 2
    idx = np.asarray(found)
    centroid = source.mean(axis=0)
    radius = float(np.sqrt(np.mean(np.sum((source - centroid) ** 2, axis=1))))
    overlap = voxel_overlap(moved, target.points, overlap_voxel_m)
    if ok.sum() < 6:
        return Alignment(float(ok.mean()), np.inf, overlap, np.zeros((6, 6)), centroid, radius)
    n_t = target.normals[idx[ok]]
    r = np.einsum("ij,ij->i", n_t, moved[ok] - target.points[idx[ok]])
    n_s = n_t @ T[:3, :3]  # rows: R^T n
    J = np.hstack([np.cross(source[ok] - centroid, n_s), n_s])
    return Alignment(fitness=float(ok.mean()), rmse_m=float(np.sqrt(np.mean(r * r))),
                     overlap=overlap, information=J.T @ J, centroid=centroid, radius_m=radius)


def loop_covariance(al: Alignment, cfg: VerificationConfig, noise_m: float
                    ) -> tuple[np.ndarray, int]:
    """6x6 covariance ([rot, trans], frame j) of the registration and the number of
    degenerate directions, which get variance `inflate_sigma_m`^2 instead of their own.

    sigma^2 (JtJ)^-1 with sigma the residual RMS (floored at the sounding noise), scaled
    by `covariance_scale` because neighbouring soundings are not independent. Weak
    directions: eigenvalue / largest < `degeneracy_ratio` once rotations are scaled by
    the cloud's RMS radius (so all six are in metres).
    """
    L = max(al.radius_m, 1e-6)
    D = np.diag([1 / L] * 3 + [1.0] * 3)
    Hs = D @ al.information @ D
    lam, V = np.linalg.eigh(Hs)
    lam_max = max(lam[-1], 1e-300)
    weak = lam / lam_max < cfg.degeneracy_ratio
    sigma2 = max(al.rmse_m, noise_m) ** 2 * cfg.covariance_scale
    var = np.where(weak, cfg.inflate_sigma_m**2, sigma2 / np.maximum(lam, 1e-300))
    C_c = D @ (V * var) @ V.T @ D
    c = al.centroid
    Ad = np.eye(6)
    Ad[3:, :3] = np.array([[0, -c[2], c[1]], [c[2], 0, -c[0]], [-c[1], c[0], 0]])
    C = Ad @ C_c @ Ad.T
    return 0.5 * (C + C.T), int(weak.sum())


def fine_register(target: Cloud, source: Cloud, T_init: np.ndarray, cfg: VerificationConfig, *,
                  voxel_m: float, max_distance_m: float, iterations: int,
                  step_m: float) -> np.ndarray:
    """T_target_source refined by the configured back end from T_init, in one round of at
    most `iterations` iterations; small_gicp stops once an iteration moves the source by
    less than `step_m` (and 0.1 degrees)."""
    if cfg.method == "small_gicp":
        import small_gicp

        res = small_gicp.align(target.native, source.native, target.tree, T_init,
                               registration_type="GICP", max_correspondence_distance=max_distance_m,
                               num_threads=cfg.threads, max_iterations=iterations,
                               translation_epsilon=step_m)
        return np.asarray(res.T_target_source)
    if cfg.method == "open3d_gicp":
        o3d = require("open3d", "verification.method open3d_gicp")
        reg = o3d.pipelines.registration

        def cloud(p: np.ndarray):
            return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))

        res = reg.registration_generalized_icp(
            cloud(source.points), cloud(target.points), max_distance_m, T_init,
            reg.TransformationEstimationForGeneralizedICP(),
            reg.ICPConvergenceCriteria(1e-6, 1e-6, iterations))
        return np.asarray(res.transformation)
    from kiss_icp.mapping import VoxelHashMap
    from kiss_icp.registration import Registration

    vmap = VoxelHashMap(voxel_size=voxel_m, max_distance=1e9, max_points_per_voxel=20)
    vmap.add_points(target.points)
    sigma = max_distance_m / 3.0
    return Registration(max_num_iterations=iterations, convergence_criterion=1e-4,
                        max_num_threads=cfg.threads).align_points_to_map(
        source.points, vmap, T_init, 3.0 * sigma, sigma / 3.0)


def verify(target: PlacedCrop, source: PlacedCrop, max_shift_m: float, *,
           cfg: VerificationConfig, half_size_m: float) -> Verification:
    """Register keyframe j's full crop (`source`) onto keyframe i's (`target`).

    `max_shift_m` bounds the correction to the relative pose their poses give (the gate);
    lengths not given in metres scale with the crop half-size d. The coarse offset is
    searched on the crops placed by their poses; ICP runs coarse to fine in the body frames,
    a round per entry of the schedules, each cloud down-sampled once per voxel size.
    """
    start = time.perf_counter()
    pose_i, pose_j = target.pose, source.pose
    T_dr = np.linalg.solve(pose_i, pose_j)
    cell = cfg.coarse_cell_frac * half_size_m
    none = np.full((6, 6), np.nan)

    def result(accepted, reason, T, cov=none, al=None, degenerate=0):
        corr = float(np.linalg.norm(T[:2, 3] - T_dr[:2, 3]))
        return Verification(accepted=accepted, reason=reason, T=T, covariance=cov,
                            overlap=al.overlap if al else 0.0, fitness=al.fitness if al else 0.0,
                            rmse_m=al.rmse_m if al else np.inf, correction_m=corr,
                            degenerate=degenerate, seconds=time.perf_counter() - start)

    coarse = coarse_offset(target.world(), source.world(), cell, max_shift_m, cfg.min_overlap)
    if coarse is None:
        return result(False, "coarse: crops do not overlap", T_dr)
    shift, ncc = coarse
    if ncc < cfg.min_coarse_ncc:
        return result(False, f"coarse: height NCC {ncc:.2f} < {cfg.min_coarse_ncc}", T_dr)
    shifted = np.eye(4)
    shifted[:3, 3] = shift
    T = np.linalg.solve(pose_i, shifted @ pose_j)
    overlap_voxel = cfg.overlap_voxel_frac * half_size_m
    least = cfg.min_overlap - cfg.overlap_slack

    def too_little(shared: float, step: str) -> str | None:
        return (f"{step}: overlap {shared:.2f} < {cfg.min_overlap} less "
                f"{cfg.overlap_slack}") if shared < least else None

    reason = too_little(voxel_overlap(transform(T, source.body), target.body, overlap_voxel),
                        "coarse")
    if reason:
        return result(False, reason, T_dr)
    rounds = list(zip(cfg.correspondence_schedule, cfg.voxel_schedule, cfg.iteration_schedule))
    for k, (factor, voxel_frac, iterations) in enumerate(rounds):
        voxel = voxel_frac * half_size_m
        tgt, src = (_cloud(crop, voxel, cfg.threads) for crop in (target, source))
        T = fine_register(tgt, src, T, cfg, voxel_m=voxel, max_distance_m=factor * cell,
                          iterations=iterations, step_m=cfg.convergence_frac * half_size_m)
        if k + 1 < len(rounds):  # before the next round, on this one's clouds (0.3 ms; the
            #   full crops' overlap within 0.024)
            reason = too_little(voxel_overlap(transform(T, src.points), tgt.points,
                                              overlap_voxel), f"icp round {k + 1}")
            if reason:
                return result(False, reason, T)
    final_distance = cfg.correspondence_schedule[-1] * cell
    al = analyse_alignment(tgt, src.points, T, final_distance, overlap_voxel)
    if al.overlap < cfg.min_overlap:
        return result(False, f"icp: overlap {al.overlap:.2f} < {cfg.min_overlap}", T, al=al)
    max_rmse = cfg.max_rmse_frac * half_size_m
    if not al.rmse_m <= max_rmse:
        return result(False, f"icp: residual {al.rmse_m:.3f} m > {max_rmse:.3f} m", T, al=al)
    corr = float(np.linalg.norm(T[:2, 3] - T_dr[:2, 3]))
    if corr > max_shift_m + cell:
        return result(False, f"icp: moved {corr:.1f} m, beyond the DR gate {max_shift_m:.1f} m",
                      T, al=al)
    cov, degenerate = loop_covariance(al, cfg, cfg.noise_floor_frac * half_size_m)
    return result(True, "accepted", T, cov, al, degenerate)


def _verify_item(item: tuple[tuple, tuple, float], cfg: VerificationConfig,
                 half_size_m: float) -> Verification:
    """`verify` on one ((body, pose, key) of the target, the same of the source, max shift)."""
    target, source, shift = item
    return verify(PlacedCrop(*target), PlacedCrop(*source), shift, cfg=cfg,
                  half_size_m=half_size_m)


class _Crops:
    """Keyframes' full crops from `crop_of`, each made on first use and kept while among the
    last 64 used (the windows' searches return to the same old keyframes), wherever the
    verification runs: in this process, or in each worker of a local pool that holds it."""

    def __init__(self, crop_of: Callable[[int], np.ndarray]) -> None:
        self.crop_of, self._recent = crop_of, Recent(64)

    def __getitem__(self, k: int) -> np.ndarray:
        return self._recent.get(k, partial(self.crop_of, k))


class LoopVerifier:
    """Registers proposed loops (at most `max_per_query` per query keyframe and `per_pass`
    per revisiting pass, those using least of their gate first) in the frame the caller
    places the keyframes in. Crops come from `crop_of(k)`, the keyframe's full crop in its
    own (DR) body frame, made where the pair is registered (a local pool's workers hold
    `crop_of`; a cluster gets each crop once and keeps it) and down-sampled once per worker
    while among the last 32 clouds it made."""

    def __init__(self, cfg: VerificationConfig, *, half_size_m: float,
                 crop_of: Callable[[int], np.ndarray], pass_keyframes: int = 1) -> None:
        if cfg.max_per_query == "auto":
            raise ValueError("verification.max_per_query is auto: pass "
                             "BathySlamConfig.resolved().verification")
        self.cfg, self.half_size_m = cfg, half_size_m
        self.pass_keyframes = pass_keyframes
        self._key = uuid.uuid4().hex  # names this verifier's crops among an executor's shared
        #   data and their clouds in the workers' caches
        self._crops = _Crops(crop_of)

    @classmethod
    def from_config(cls, cfg: VerificationConfig, *, half_size_m: float,
                    crop_of: Callable[[int], np.ndarray], pass_keyframes: int = 1
                    ) -> "LoopVerifier":
        return cls(cfg, half_size_m=half_size_m, crop_of=crop_of, pass_keyframes=pass_keyframes)

    def select(self, candidates: Sequence[Candidate], distance_m: Sequence[float]
               ) -> list[int]:
        """Indices of the candidates to register, in input order: per query, those that use
        least of their gate (`distance_m`, each pair's in the estimate, over its gate) first,
        at most `max_per_query` (0: all) and at most `per_pass` (0: all) whose matches lie
        within `pass_keyframes` - 1 keyframes of each other (one pass over the query's
        crop)."""
        cap, per_pass, r = self.cfg.max_per_query, self.cfg.per_pass, self.pass_keyframes
        used = [d / c.gate_m for c, d in zip(candidates, distance_m)]
        by_query: dict[int, list[int]] = {}
        for n, c in enumerate(candidates):
            by_query.setdefault(c.query, []).append(n)
        chosen = []
        for ns in by_query.values():
            picked: list[int] = []
            for n in sorted(ns, key=lambda n: used[n]):
                if cap and len(picked) == cap:
                    break
                if per_pass and sum(abs(candidates[m].match - candidates[n].match) < r
                                    for m in picked) >= per_pass:
                    continue
                picked.append(n)
            chosen += picked
        return sorted(chosen)

    def verify(self, requests: Sequence[Request], *, poses: np.ndarray, pool
               ) -> list[Verification]:
        """Register each request: keyframe `query`'s crop onto keyframe `match`'s, each placed
        by `poses` (keyframes, 4, 4: body -> the search frame), the query's moved on by the
        request's `seed` where it has one (a place match). Runs on `pool` (any
        `compute.executor`)."""
        held = pool.hold(self._crops)
        crops = {k: pool.shared((self._key, k), partial(operator.getitem, held, k))
                 for k in {k for r in requests for k in (r.match, r.query)}}
        items = [((crops[r.match], poses[r.match], (self._key, r.match)),  # plain tuples: a
                  (crops[r.query], poses[r.query] if r.seed is None else r.seed @ poses[r.query],
                   (self._key, r.query)),  # cluster resolves the crops in them
                  r.max_shift_m) for r in requests]
        return pool.map(partial(_verify_item, cfg=self.cfg, half_size_m=self.half_size_m), items)

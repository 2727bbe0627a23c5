"""Position-free place recognition: do two crops show the same seabed, wherever they are?

PCSS's `nearest` pairing compares crops where dead reckoning put them, so once the drift
exceeds the crop it compares different ground. Here each crop becomes a height grid about
its own centre, high-passed (the regional slope and depth are the same everywhere and would
make every pair alike), and the masked normalised cross-correlation (`masked_ncc`) of the
two grids is taken over every horizontal shift and a few yaws about the common orientation
(the crops come in the DR world axes, so up to the DR heading error). The score is the best
NCC's significance (Fisher z times sqrt(cells - 3)) over shifts where the grids share at
least `min_overlap` of the smaller crop; heights are clipped to 3 robust sigmas first (one
sonar spike outweighs centimetres of relief). The shift and yaw of the best score are the
coarse alignment. Per crop the grids and their spectra are
computed once (`PlaceGrid`), so a pair costs a few small inverse FFTs.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
from scipy import fft, ndimage

from bathyslam.config import PlaceConfig
from bathyslam.registration import height_grid

_R_MAX = 1.0 - 1e-9  # NCC clipped below 1 so that its Fisher z stays finite


@dataclass(frozen=True)
class PlaceGrid:
    """A crop prepared for place matching: its centre, grid spacing, and per yaw (first the
    unrotated one) the spectra of the mask, the high-passed heights and their squares."""

    centre: np.ndarray  # (3,) the crop's centroid
    cell_m: float
    n: int  # grid side (cells)
    cells: int  # covered cells of the unrotated grid
    yaws: np.ndarray  # (Y,) radians, the unrotated one first
    spectra: np.ndarray  # (Y, 3, P, P // 2 + 1) rfft2 of mask, f, f^2


@dataclass(frozen=True)
class PlaceMatch:
    """The best overlay of crop b on crop a: its score (the NCC's significance), NCC, yaw
    (rad) and shift, which put b's points on a's: p -> R(yaw) (p - centre_b) + centre_a +
    [shift, 0]."""

    score: float
    ncc: float
    yaw: float
    shift_m: np.ndarray  # (2,)
    overlap: float  # shared cells / the smaller crop's cells

    def transform(self, a: PlaceGrid, b: PlaceGrid) -> np.ndarray:
        """4x4 transform of b's points onto a's (heights aligned at the centroids)."""
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = a.centre + np.r_[self.shift_m, 0.0] - R @ b.centre
        return T


def place_grid(points: np.ndarray, cfg: PlaceConfig, *, cell_m: float, radius_m: float
               ) -> PlaceGrid:
    """Grids of a crop (N, 3) about its centroid at `cell_m`, one per searched yaw, covering
    `radius_m` around it (crops to be compared need the same cell and radius)."""
    centre = points.mean(axis=0)
    rel = points - centre
    n = int(np.ceil(2 * radius_m / cell_m)) + 2
    P = fft.next_fast_len(2 * n - 1, real=True)
    steps = int(np.floor(cfg.yaw_deg / cfg.yaw_step_deg + 1e-9)) if cfg.yaw_step_deg > 0 else 0
    yaws = np.radians(cfg.yaw_step_deg * np.r_[0, np.arange(1, steps + 1), -np.arange(1, steps + 1)])
    origin = np.full(2, -0.5 * n * cell_m)
    layers, cells = [], 0
    for k, yaw in enumerate(yaws):
        c, s = np.cos(yaw), np.sin(yaw)
        xy = rel[:, :2] @ np.array([[c, s], [-s, c]])
        z, mask = height_grid(np.column_stack([xy, rel[:, 2]]), origin, cell_m, (n, n))
        f = _clipped(_high_pass(z, mask, cfg.highpass_frac * n), mask)
        if k == 0:
            cells = int(mask.sum())
        layers.append(np.stack([mask, f, f * f]))
    spectra = fft.rfft2(np.array(layers), s=(P, P), axes=(-2, -1))
    return PlaceGrid(centre=centre, cell_m=cell_m, n=n, cells=cells, yaws=yaws, spectra=spectra)


def _high_pass(z: np.ndarray, mask: np.ndarray, sigma_cells: float) -> np.ndarray:
    """Heights minus their masked Gaussian low-pass (sigma in cells), zero outside the mask."""
    if sigma_cells <= 0:
        return z * mask
    low = ndimage.gaussian_filter(z * mask, sigma_cells, mode="constant")
    weight = ndimage.gaussian_filter(mask, sigma_cells, mode="constant")
    return np.where(mask > 0, z - low / np.maximum(weight, 1e-12), 0.0)


def _clipped(f: np.ndarray, mask: np.ndarray, k: float = 3.0) -> np.ndarray:
    """Heights clipped to k robust sigmas (MAD) about their median: a sonar spike of metres
    in one cell would otherwise outweigh centimetres of relief everywhere else."""
    v = f[mask > 0]
    if not len(v):
        return f
    med = np.median(v)
    spread = k * 1.4826 * np.median(np.abs(v - med)) + 1e-12
    return np.where(mask > 0, np.clip(f, med - spread, med + spread), 0.0)


def place_match(a: PlaceGrid, b: PlaceGrid, min_overlap: float, *,
                around_m: np.ndarray | None = None, within_m: float = np.inf) -> PlaceMatch:
    """The most significant NCC of b (at each of its yaws) over a, over every shift that
    shares at least `min_overlap` of the smaller crop's cells (score -inf when none does)
    and, with `around_m` (2,), lies within `within_m` of it (a prior from positions)."""
    if a.spectra.shape[-2:] != b.spectra.shape[-2:] or a.cell_m != b.cell_m:
        raise ValueError("place grids of different sizes: prepare both with one cell and config")
    P = a.spectra.shape[-2]
    A = a.spectra[0]  # a unrotated: mask, f, f^2
    B = np.conj(b.spectra)  # (Y, 3, ...)
    # correlations c[k] = sum_x a[x + k] b[x]: overlap, sums of f and g, f^2, g^2, f g
    prods = np.stack([A[0] * B[:, 0], A[1] * B[:, 0], A[0] * B[:, 1],
                      A[2] * B[:, 0], A[0] * B[:, 2], A[1] * B[:, 1]], axis=1)
    n_, sf, sg, sff, sgg, sfg = np.moveaxis(fft.irfft2(prods, s=(P, P), axes=(-2, -1)), 1, 0)
    n_ = np.round(n_)
    safe = np.maximum(n_, 1.0)
    var_f = np.maximum(sff - sf * sf / safe, 0.0)
    var_g = np.maximum(sgg - sg * sg / safe, 0.0)
    den = np.sqrt(var_f * var_g)
    need = max(min_overlap * min(a.cells, b.cells), 3.0)
    ok = (n_ >= need) & (den > 1e-12)
    if around_m is not None:
        cells = np.fft.fftfreq(P, 1.0 / P) * a.cell_m  # shift of each index, metres
        ok &= np.hypot(cells[:, None] - around_m[0], cells[None, :] - around_m[1]) <= within_m
    ncc = np.clip((sfg - sf * sg / safe) / np.maximum(den, 1e-300), -_R_MAX, _R_MAX)
    # significance of the correlation (Fisher z times sqrt(n - 3)): a peak NCC over few cells
    # is weaker evidence than the same NCC over many
    z = np.where(ok, np.arctanh(ncc) * np.sqrt(np.maximum(n_ - 3.0, 0.0)), -np.inf)
    k = int(np.argmax(z))
    if not np.isfinite(z.flat[k]):
        return PlaceMatch(score=-np.inf, ncc=-1.0, yaw=0.0, shift_m=np.zeros(2), overlap=0.0)
    y, i, j = np.unravel_index(k, ncc.shape)
    shift = np.array([i if i < P // 2 else i - P, j if j < P // 2 else j - P], dtype=float)
    # grid index 0 is x, 1 is y (height_grid's layout); b's grid moved by `shift` cells
    return PlaceMatch(score=float(z.flat[k]), ncc=float(ncc.flat[k]), yaw=float(b.yaws[y]),
                      shift_m=shift * a.cell_m,
                      overlap=float(n_.flat[k] / max(min(a.cells, b.cells), 1)))


def place_score(cloud_a: np.ndarray, cloud_b: np.ndarray, config: PlaceConfig | None = None,
                *, cell_m: float | None = None) -> float:
    """How alike two crops' seabeds are (higher = more alike), whatever their
    positions: the crops are given in a common orientation (the DR world axes), not a common
    position. `cell_m` defaults to the larger crop's diameter over `config.cells`; a crop of
    fewer than 3 points scores -inf."""
    cfg = config or PlaceConfig()
    a, b = (np.asarray(c, dtype=np.float64).reshape(-1, 3) for c in (cloud_a, cloud_b))
    for name, c in (("cloud_a", a), ("cloud_b", b)):
        if not np.isfinite(c).all():
            raise ValueError(f"place_score: {name} has non-finite coordinates")
    if len(a) < 3 or len(b) < 3:
        return -np.inf
    radius = max(np.sqrt(((c[:, :2] - c[:, :2].mean(axis=0)) ** 2).sum(axis=1).max())
                 for c in (a, b))
    cell = cell_m if cell_m is not None else 2 * radius / cfg.cells
    grids = [place_grid(c, cfg, cell_m=cell, radius_m=radius) for c in (a, b)]
    return place_match(*grids, cfg.min_overlap).score


class PlaceScorer:
    """`place_match` of keyframe pairs with d-sized grids (cells across 2 d, covering a square
    crop's corners), each keyframe's grids prepared once, on first use."""

    def __init__(self, clouds: Sequence[np.ndarray], cfg: PlaceConfig, *, half_size_m: float):
        self.clouds, self.cfg = clouds, cfg
        self.cell_m, self.radius_m = 2 * half_size_m / cfg.cells, np.sqrt(2) * half_size_m
        self._grids: dict[int, PlaceGrid] = {}

    def grid(self, k: int) -> PlaceGrid:
        if k not in self._grids:
            self._grids[k] = place_grid(self.clouds[k], self.cfg, cell_m=self.cell_m,
                                        radius_m=self.radius_m)
        return self._grids[k]

    def match(self, i: int, j: int, *, relative: np.ndarray | None = None,
              within_m: float = np.inf) -> PlaceMatch:
        """The best overlay of keyframe j's crop on keyframe i's; with `relative` (4x4, the
        transform a position estimate applies to j's crop relative to i's; identity: where
        the crops lie), only shifts within `within_m` of the placement it implies."""
        a, b = self.grid(i), self.grid(j)
        around = None
        if relative is not None:
            around = (relative[:3, :3] @ b.centre + relative[:3, 3] - a.centre)[:2]
        return place_match(a, b, self.cfg.min_overlap, around_m=around, within_m=within_m)


class PlaceSearch:
    """The place score where PCSS cannot see (`pcss.place_search: true`): among a window's
    gated candidate pairs that PCSS did not call loops (crops the estimate puts too far
    apart to share ground), per query keyframe the `top_k` whose place score passes
    `threshold`, each with the match that seeds its verification."""

    def __init__(self, cfg: PlaceConfig, *, threshold: float, top_k: int, half_size_m: float):
        self.cfg, self.threshold, self.top_k, self.half_size_m = cfg, threshold, top_k, half_size_m
        self.scorer: PlaceScorer | None = None

    def add_keyframes(self, clouds: Sequence[np.ndarray]) -> None:
        """The keyframes' crops in the DR frame (grids made on first use)."""
        self.scorer = PlaceScorer(clouds, self.cfg, half_size_m=self.half_size_m)

    def propose(self, pairs: np.ndarray, skip: np.ndarray, *, correction: np.ndarray,
                gates_m: np.ndarray) -> dict[int, PlaceMatch]:
        """{pair index: match} of the proposals among `pairs` (n, 2) [match, query], leaving
        out those where `skip` (n,) is True; a match must place the query's crop within the
        pair's gate of where the estimate does (`correction`: keyframes' DR -> estimate)."""
        best: dict[int, list[tuple[float, int, PlaceMatch]]] = {}
        for k, (i, q) in enumerate(np.asarray(pairs).reshape(-1, 2)):
            if skip[k]:
                continue
            relative = np.linalg.solve(correction[i], correction[q])
            m = self.scorer.match(int(i), int(q), relative=relative, within_m=float(gates_m[k]))
            if m.score > self.threshold:
                best.setdefault(int(q), []).append((-m.score, k, m))
        return {k: m for found in best.values() for _, k, m in sorted(found)[:self.top_k]}

    @property
    def seed_shift_m(self) -> float:
        """How far verification's coarse step searches around the seed: two grid cells."""
        return 2 * self.scorer.cell_m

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

from bathyslam.candidates import Candidate
from bathyslam.config import PcssConfig, PlaceConfig
from bathyslam.geometry import height_grid
from bathyslam.registration import ncc_terms


_R_MAX = 1.0 - 1e-6  # NCC clipped below 1 so that its Fisher z stays finite (in float32)


@dataclass(frozen=True)
class GridSize:
    """The cell, grid side `n` and FFT side of the place grids of a set of crops. Each grid
    is centred on its crop's box; `n` holds every crop turned by every searched yaw, and the
    FFT side every shift at which an unturned crop and a turned one touch, so that the
    circular correlation never wraps one shift onto another."""

    cell_m: float
    n: int
    fft_n: int

    @classmethod
    def for_crops(cls, clouds: Sequence[np.ndarray], cfg: PlaceConfig, *, cell_m: float
                  ) -> "GridSize":
        half = np.array([np.ptp(c[:, :2], axis=0) / 2 for c in clouds]).reshape(-1, 2)
        c, s = np.abs(np.cos(_yaws(cfg)))[:, None], np.abs(np.sin(_yaws(cfg)))[:, None]
        # half-sides of each crop's box turned by each yaw, x and y (a box's bound)
        turned = max(float(np.max(c * half[:, 0] + s * half[:, 1], initial=0.0)),
                     float(np.max(s * half[:, 0] + c * half[:, 1], initial=0.0)))
        reach = int(np.floor((float(half.max(initial=0.0)) + turned) / cell_m)) + 1
        return cls(cell_m=cell_m, n=int(np.ceil(2 * turned / cell_m)) + 2,
                   fft_n=fft.next_fast_len(2 * reach + 2, real=True))


@dataclass(frozen=True)
class PlaceGrid:
    """A crop prepared for place matching: its centre, grid size, and per yaw (first the
    unturned one) the spectra of the mask, the high-passed heights and their squares."""

    centre: np.ndarray  # (3,) the crop's box centre in x, y; its mean height
    size: GridSize
    cells: int  # covered cells of the unturned grid
    yaws: np.ndarray  # (Y,) radians, the unturned one first
    spectra: np.ndarray  # (Y, 3, F, F // 2 + 1) complex64: rfft2 of mask, f, f^2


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
        """4x4 transform of b's points onto a's (heights aligned at the mean heights)."""
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = a.centre + np.r_[self.shift_m, 0.0] - R @ b.centre
        return T


def _yaws(cfg: PlaceConfig) -> np.ndarray:
    """The searched yaws (rad): 0 first, then +-step, +-2 step, ... up to +-yaw_deg."""
    steps = int(np.floor(cfg.yaw_deg / cfg.yaw_step_deg + 1e-9)) if cfg.yaw_step_deg > 0 else 0
    turns = np.arange(1, steps + 1)
    return np.radians(cfg.yaw_step_deg * np.r_[0, turns, -turns])


def place_grid(points: np.ndarray, cfg: PlaceConfig, size: GridSize) -> PlaceGrid:
    """Grids of a crop (N, 3) about its box centre, one per searched yaw (crops to be
    compared need one `size`, made for all of them by `GridSize.for_crops`)."""
    lo, hi = points[:, :2].min(axis=0), points[:, :2].max(axis=0)
    centre = np.r_[(lo + hi) / 2, points[:, 2].mean()]
    rel = points - centre
    n, yaws = size.n, _yaws(cfg)
    origin = np.full(2, -0.5 * n * size.cell_m)
    layers, cells = [], 0
    for k, yaw in enumerate(yaws):
        c, s = np.cos(yaw), np.sin(yaw)
        xy = rel[:, :2] @ np.array([[c, s], [-s, c]])
        z, mask = height_grid(np.column_stack([xy, rel[:, 2]]), origin, size.cell_m, (n, n))
        f = _clipped(_high_pass(z, mask, cfg.highpass_frac * n), mask)
        if k == 0:
            cells = int(mask.sum())
        layers.append(np.stack([mask, f, f * f]))
    spectra = fft.rfft2(np.array(layers, dtype=np.float32), s=(size.fft_n,) * 2, axes=(-2, -1))
    return PlaceGrid(centre=centre, size=size, cells=cells, yaws=yaws, spectra=spectra)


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
    if a.size != b.size:
        raise ValueError("place grids of different sizes: prepare both with one GridSize")
    F, cell = a.size.fft_n, a.size.cell_m
    shifts = np.fft.fftfreq(F, 1.0 / F)  # cells of each index (GridSize: no wrapping)
    allowed = None
    if around_m is not None:
        allowed = np.hypot(shifts[:, None] * cell - around_m[0],
                           shifts[None, :] * cell - around_m[1]) <= within_m
    need = max(min_overlap * min(a.cells, b.cells), 3.0)
    # one yaw at a time: the temporaries stay small enough for malloc to reuse (all yaws at
    # once took 2 or 4 ms a pair by the allocator's history, one at a time 2.3 steadily)
    best = max((_best_shift(a.spectra[0], b.spectra[y], need, allowed) + (y,)
                for y in range(len(b.yaws))), key=lambda found: found[0])
    score, ncc, cells, k, y = best
    if not np.isfinite(score):
        return PlaceMatch(score=-np.inf, ncc=-1.0, yaw=0.0, shift_m=np.zeros(2), overlap=0.0)
    i, j = divmod(k, F)
    # grid index 0 is x, 1 is y (height_grid's layout); b's grid moved by the shift
    return PlaceMatch(score=score, ncc=ncc, yaw=float(b.yaws[y]),
                      shift_m=np.array([shifts[i], shifts[j]]) * cell,
                      overlap=cells / max(min(a.cells, b.cells), 1))


def _best_shift(A: np.ndarray, B: np.ndarray, need: float, allowed: np.ndarray | None
                ) -> tuple[float, float, float, int]:
    """(significance, NCC, shared cells, flat shift index) of the best shift of grid b over
    grid a, from their spectra (3, F, F // 2 + 1) of mask, f, f^2, in float32 (the best
    shifts' NCC agrees with float64 to ~1e-5 at half the time)."""
    F = A.shape[-2]
    B = np.conj(B)
    # correlations c[k] = sum_x a[x + k] b[x]: overlap, sums of f and g, f^2, g^2, f g
    prods = np.stack([A[0] * B[0], A[1] * B[0], A[0] * B[1], A[2] * B[0], A[0] * B[2],
                      A[1] * B[1]])
    n, sf, sg, sff, sgg, sfg = fft.irfft2(prods, s=(F, F), axes=(-2, -1))
    n = np.round(n)
    cov, den, _ = ncc_terms(n, sf, sg, sff, sgg, sfg)
    ok = (n >= need) & (den > 1e-12)
    if allowed is not None:
        ok &= allowed
    ncc = np.clip(cov / np.maximum(den, 1e-30), -_R_MAX, _R_MAX)
    # significance of the correlation (Fisher z times sqrt(n - 3)): a peak NCC over few cells
    # is weaker evidence than the same NCC over many
    z = np.where(ok, np.arctanh(ncc) * np.sqrt(np.maximum(n - 3.0, 0.0)), -np.inf)
    k = int(np.argmax(z))
    return float(z.flat[k]), float(ncc.flat[k]), float(n.flat[k]), k


def place_score(cloud_a: np.ndarray, cloud_b: np.ndarray, config: PlaceConfig | None = None,
                *, cell_m: float | None = None) -> float:
    """How alike two crops' seabeds are (higher = more alike), whatever their
    positions: the crops are given in a common orientation (the DR world axes), not a common
    position. `cell_m` defaults to the larger crop's widest side over `config.cells`; a crop of
    fewer than 3 points scores -inf."""
    cfg = config or PlaceConfig()
    a, b = (np.asarray(c, dtype=np.float64).reshape(-1, 3) for c in (cloud_a, cloud_b))
    for name, c in (("cloud_a", a), ("cloud_b", b)):
        if not np.isfinite(c).all():
            raise ValueError(f"place_score: {name} has non-finite coordinates")
    if len(a) < 3 or len(b) < 3:
        return -np.inf
    side = max(float(np.ptp(c[:, :2], axis=0).max()) for c in (a, b))
    size = GridSize.for_crops((a, b), cfg, cell_m=cell_m or max(side, 1e-9) / cfg.cells)
    grids = [place_grid(c, cfg, size) for c in (a, b)]
    return place_match(*grids, cfg.min_overlap).score


class PlaceScorer:
    """`place_match` of keyframe pairs with grids of `cells` across 2 d, sized for all the
    crops, each keyframe's grids prepared once, on first use."""

    def __init__(self, clouds: Sequence[np.ndarray], cfg: PlaceConfig, *, half_size_m: float):
        self.clouds, self.cfg = clouds, cfg
        self.size = GridSize.for_crops(clouds, cfg, cell_m=2 * half_size_m / cfg.cells)
        self._grids: dict[int, PlaceGrid] = {}

    def grid(self, k: int) -> PlaceGrid:
        if k not in self._grids:
            self._grids[k] = place_grid(self.clouds[k], self.cfg, self.size)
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
    candidate pairs that PCSS did not call loops (crops the estimate puts too far apart to
    share ground: inside the gate, or past it out to `gate_sigmas`), per query keyframe the
    `top_k` whose place score passes `threshold`, each with the match that seeds its
    verification."""

    def __init__(self, cfg: PlaceConfig, *, threshold: float, top_k: int, half_size_m: float,
                 gate_sigmas: float = 0.0, candidates: int = 0):
        self.cfg, self.threshold, self.top_k, self.half_size_m = cfg, threshold, top_k, half_size_m
        self.gate_sigmas, self.candidates = gate_sigmas, candidates
        self.scorer: PlaceScorer | None = None

    @classmethod
    def from_config(cls, pcss: PcssConfig, *, half_size_m: float) -> "PlaceSearch":
        return cls(pcss.place, threshold=pcss.place_threshold, top_k=pcss.place_top_k,
                   half_size_m=half_size_m, gate_sigmas=pcss.place_gate_sigmas,
                   candidates=pcss.place_candidates)

    def add_keyframes(self, clouds: Sequence[np.ndarray]) -> None:
        """The keyframes' crops in the DR frame (grids made on first use)."""
        self.scorer = PlaceScorer(clouds, self.cfg, half_size_m=self.half_size_m)

    def propose(self, candidates: Sequence[Candidate], *, correction: np.ndarray
                ) -> dict[int, PlaceMatch]:
        """{index into `candidates`: match} of the proposals; a match must place the query's
        crop within the pair's gate of where the estimate does (`correction`: keyframes' DR
        -> estimate)."""
        best: dict[int, list[tuple[float, int, PlaceMatch]]] = {}
        for k, c in enumerate(candidates):
            relative = np.linalg.solve(correction[c.match], correction[c.query])
            m = self.scorer.match(c.match, c.query, relative=relative, within_m=c.gate_m)
            if m.score > self.threshold:
                best.setdefault(c.query, []).append((-m.score, k, m))
        return {k: m for found in best.values() for _, k, m in sorted(found)[:self.top_k]}

    @property
    def seed_shift_m(self) -> float:
        """How far verification's coarse step searches around the seed: two grid cells."""
        return 2 * self.scorer.size.cell_m

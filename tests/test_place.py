"""Position-free place recognition (`pcss.place`): the FFT search against a brute-force loop
over every shift and yaw, and what it must find on terrain (a shifted, turned, spiky copy)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import fft

from bathyslam.config import PlaceConfig
from bathyslam.pcss import place_score
from bathyslam.pcss.place import _R_MAX, GridSize, place_grid, place_match
from bathyslam.sim.terrain import fractal_field


def _layers(grid) -> np.ndarray:
    """The grids (Y, 3, n, n) behind a PlaceGrid's spectra: mask, f, f^2 (float64)."""
    F, n = grid.size.fft_n, grid.size.n
    return fft.irfft2(grid.spectra.astype(np.complex128), s=(F, F), axes=(-2, -1))[..., :n, :n]


def _brute_force(a, b, min_overlap: float, around=None, within: float = np.inf
                 ) -> dict[tuple[int, int, int], tuple[float, float]]:
    """{(yaw index, shift x, shift y): (significance, NCC)} of every admissible overlay, by
    looping over every shift in float64."""
    A, B = _layers(a)[0], _layers(b)
    n, cell = a.size.n, a.size.cell_m
    need = max(min_overlap * min(a.cells, b.cells), 3.0)
    found = {}
    for y in range(len(B)):
        for k in range(-(n - 1), n):
            for m in range(-(n - 1), n):
                # b[x] lies on a[x + (k, m)]
                ia, ib = slice(max(k, 0), n + min(k, 0)), slice(max(-k, 0), n - max(k, 0))
                ja, jb = slice(max(m, 0), n + min(m, 0)), slice(max(-m, 0), n - max(m, 0))
                if around is not None and np.hypot(k * cell - around[0],
                                                   m * cell - around[1]) > within:
                    continue
                both = (A[0][ia, ja] > 0.5) & (B[y, 0][ib, jb] > 0.5)
                cells = int(both.sum())
                if cells < need:
                    continue
                f, g = A[1][ia, ja][both], B[y, 1][ib, jb][both]
                if f.std() * g.std() <= 1e-6:
                    continue
                r = min(np.corrcoef(f, g)[0, 1], _R_MAX)
                found[y, k, m] = (np.arctanh(r) * np.sqrt(cells - 3), r)
    return found


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**31), yaw_step=st.sampled_from([0, 10.0]),
       overlap=st.sampled_from([0.3, 0.6]), highpass=st.sampled_from([0.0, 0.3]),
       prior=st.booleans())
def test_fft_search_matches_a_loop_over_every_shift_and_yaw(seed, yaw_step, overlap, highpass,
                                                            prior):
    """The float32 FFT search finds the best overlay of a float64 loop (or one that ties
    with it to float32 precision), with its NCC, however the crops lie in their grids."""
    rng = np.random.default_rng(seed)
    cfg = PlaceConfig(yaw_deg=yaw_step, yaw_step_deg=max(yaw_step, 1.0), min_overlap=overlap,
                      highpass_frac=highpass)
    clouds = [np.column_stack([rng.uniform(-10, 10, (n, 2)) + rng.uniform(-50, 50, 2),
                               rng.normal(size=n)]) for n in rng.integers(40, 160, 2)]
    size = GridSize.for_crops(clouds, cfg, cell_m=2.5)
    a, b = (place_grid(c, cfg, size) for c in clouds)
    around, within = (rng.uniform(-8, 8, 2), 9.0) if prior else (None, np.inf)
    got = place_match(a, b, overlap, around_m=around, within_m=within)
    found = _brute_force(a, b, overlap, around, within)
    if not found:
        assert got.score == -np.inf
        return
    best = max(z for z, _ in found.values())
    assert got.score == pytest.approx(best, rel=1e-4, abs=1e-4)
    k, m = np.round(got.shift_m / 2.5).astype(int)
    z, r = found[int(np.flatnonzero(b.yaws == got.yaw)[0]), k, m]
    assert z == pytest.approx(best, rel=1e-4, abs=1e-4)
    assert got.ncc == pytest.approx(r, abs=1e-5)


def _seabed(seed: int, size_m: float = 400.0, res: float = 1.0):
    """A fractal seabed sampled by a function of world x, y (metres, origin at a corner)."""
    from scipy import ndimage

    n = int(size_m / res)
    h = 3.0 * fractal_field((n, n), res, 3.2, 200.0, np.random.default_rng(seed))
    return lambda x, y: ndimage.map_coordinates(h, [y / res, x / res], order=1, mode="nearest")


def _crop(height, centre, half: float, yaw_deg: float, rng, n: int = 6000) -> np.ndarray:
    """Points of a square crop around `centre`, as a vehicle whose heading is off by
    `yaw_deg` would place them (turned about the centre)."""
    local = rng.uniform(-half, half, (n, 2))
    world = local + centre
    z = height(world[:, 0], world[:, 1]) + rng.normal(0, 0.05, n)
    t = np.radians(yaw_deg)
    R = np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])
    return np.column_stack([local @ R.T + centre + [1000.0, -500.0], z])


def test_a_moved_turned_copy_scores_above_other_seabeds_and_its_transform_undoes_it():
    rng = np.random.default_rng(4)
    seabed, other = _seabed(1), _seabed(2)
    a = _crop(seabed, np.array([200.0, 200.0]), 50.0, 0.0, rng)
    b = _crop(seabed, np.array([225.0, 185.0]), 50.0, -10.0, rng)  # 29 m away, 10 deg off
    unrelated = [_crop(other, np.array([200.0, 200.0]), 50.0, 0.0, rng),
                 _crop(seabed, np.array([80.0, 320.0]), 50.0, 0.0, rng)]
    same = place_score(a, b)
    assert all(same > 2 * place_score(a, u) for u in unrelated)
    cfg = PlaceConfig()
    size = GridSize.for_crops((a, b), cfg, cell_m=100.0 / cfg.cells)
    ga, gb = (place_grid(c, cfg, size) for c in (a, b))
    match = place_match(ga, gb, cfg.min_overlap)
    assert np.degrees(match.yaw) == pytest.approx(10.0)
    # b's points, moved by the match, land where a saw the same ground
    T = match.transform(ga, gb)
    truth = b.copy()
    t = np.radians(10.0)
    R = np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])
    centre = np.array([225.0, 185.0]) + [1000.0, -500.0]
    truth[:, :2] = (b[:, :2] - centre) @ R.T + centre
    moved = b @ T[:3, :3].T + T[:3, 3]
    assert np.median(np.linalg.norm(moved[:, :2] - truth[:, :2], axis=1)) < 100.0 / cfg.cells


def test_sonar_spikes_do_not_hide_the_match():
    """A few soundings metres off (a multibeam's outliers) on centimetre relief."""
    rng = np.random.default_rng(5)
    flat = lambda x, y: 0.05 * _seabed(3)(x, y)  # noqa: E731  a few cm of relief
    a = _crop(flat, np.array([200.0, 200.0]), 50.0, 0.0, rng)
    b = _crop(flat, np.array([215.0, 190.0]), 50.0, 0.0, rng)
    far = _crop(flat, np.array([320.0, 90.0]), 50.0, 0.0, rng)
    for c in (a, b, far):
        spikes = rng.choice(len(c), len(c) // 500, replace=False)
        c[spikes, 2] += rng.choice([-1, 1], len(spikes)) * rng.uniform(5, 20, len(spikes))
    assert place_score(a, b) > 2 * place_score(a, far)


def test_bad_clouds_are_refused_or_score_lowest():
    rng = np.random.default_rng(6)
    a = np.column_stack([rng.uniform(-5, 5, (50, 2)), rng.normal(size=50)])
    b = a.copy()
    b[3, 2] = np.nan
    with pytest.raises(ValueError, match="cloud_b has non-finite"):
        place_score(a, b)
    assert place_score(a, a[:2]) == -np.inf


def test_the_journal_keeps_a_windows_place_proposals(tmp_path):
    """`run --resume` replays the place search's proposals as saved, not recomputed, in the
    npz columns journals have always had."""
    from bathyslam.journal import WindowJournal
    from bathyslam.pcss.place import PlaceMatch
    from bathyslam.pcss.similarity import Similarity
    from bathyslam.candidates import Candidate
    from bathyslam.window import Measured

    found = [Candidate(query=5, match=0, gate_m=40.0), Candidate(query=5, match=1, gate_m=41.0)]
    far = [Candidate(query=6, match=2, gate_m=90.0, past_gate=True),
           Candidate(query=6, match=3, gate_m=95.0, past_gate=True)]
    sims = [Similarity(gamma=float(k), S=np.full(6, k / 6)) for k in range(3)]
    match = PlaceMatch(score=31.5, ncc=0.8, yaw=np.radians(5), shift_m=np.array([12.5, -6.25]),
                       overlap=0.7)
    measured = [Measured(candidate=c, similarity=s) for c, s in zip(found + far[:1], sims)]
    measured[1] = Measured(candidate=found[1], similarity=sims[1], place=match)
    journal = WindowJournal(tmp_path)
    journal.save(3, measured)
    with np.load(tmp_path / "window-000003.npz") as z:
        assert set(z.files) == {"pairs", "gamma", "S", "index", "accepted", "reason", "T",
                                "covariance", "degenerate", "overlap", "fitness", "rmse_m",
                                "correction_m", "seconds", "place_index", "place_shift_m",
                                "place_score", "place_ncc", "place_yaw", "place_overlap"}
        np.testing.assert_array_equal(z["pairs"], [[0, 5], [1, 5], [2, 6]])
    back = journal.load(3, found, far)
    assert [m.candidate for m in back] == found + far[:1]  # the proposal past the gate too
    assert [m.verification for m in back] == [None] * 3
    assert [m.place is None for m in back] == [True, False, True]
    m = back[1].place
    assert (m.score, m.ncc, m.yaw, m.overlap) == (31.5, 0.8, np.radians(5), 0.7)
    np.testing.assert_array_equal(m.shift_m, [12.5, -6.25])
    assert [m.similarity.gamma for m in back] == [0.0, 1.0, 2.0]
    assert journal.load(3, found, far[1:]) is None  # the saved proposal is not among these
    assert journal.load(3, found[::-1], far) is None  # other candidates

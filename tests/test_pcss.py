"""PCSS kernels against slow brute-force versions; similarity properties; the detector."""

from __future__ import annotations

import os
import subprocess
import sys
from unittest import mock

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from bathyslam.compute import SerialExecutor, executor
from bathyslam.config import ComputeConfig, PcssConfig, SubmapConfig
from bathyslam.pcss import feature_maps, nearest, similarity
from bathyslam.pcss.features import FeatureMaps, compute_maps, smallest_eigenpair, symmetric
from bathyslam.pcss.detector import (CandidateSearch, LoopDetector, descriptor, detect,
                                     score_pairs)
from bathyslam.pcss.nearest import BucketNearest, PlanGrid, TreeNearest, nearest_index
from bathyslam.geometry import transform
from bathyslam.pcss.similarity import (EPS, _mean_similarity, all_pairs_mean, nearest_similarity,
                                       point_similarity, sort_map)
from bathyslam.submaps import Keyframe, overlap_reach_m


def terrain_cloud(n: int, seed: int, size: float = 40.0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-size / 2, size / 2, (n, 2))
    z = np.sin(xy[:, 0] / 4) + 0.5 * np.cos(xy[:, 1] / 3) + 0.05 * xy[:, 0] + rng.normal(0, 0.02, n)
    return np.column_stack([xy, z])


def brute_feature_maps(points: np.ndarray, M: int, curvature: str) -> np.ndarray:
    """Per-point loops, straight from the definitions (slow, for small clouds)."""
    n = len(points)
    d_all = np.linalg.norm(points[:, None] - points[None], axis=2)
    nbrs = [np.argsort(d_all[i], kind="stable")[:M] for i in range(n)]
    normals, curv = np.zeros((n, 3)), np.zeros(n)
    for i in range(n):
        nb = points[nbrs[i]]
        C = np.cov(nb.T, ddof=0)
        w, V = np.linalg.eigh(C)
        normals[i] = V[:, 0]
        if curvature == "surface_variation":
            curv[i] = w[0] / w.sum()
        else:
            F = V * (-1.0 if V[2, 0] < 0 else 1.0)  # normal up, right-handed tangents
            F[:, 1] = np.cross(F[:, 0], F[:, 2])
            loc = (nb - points[i]) @ F
            x, y, z = loc[:, 2], loc[:, 1], loc[:, 0]
            A = np.column_stack([x * x, y * y, x * y, x, y, np.ones_like(x)])
            a, b, c, d, e, _ = np.linalg.lstsq(A, z, rcond=None)[0]
            curv[i] = (((1 + d * d) * a + (1 + e * e) * b - 4 * a * b * c)
                       / (1 + d * d + e * e) ** 1.5)
    out = np.zeros((n, 6))
    for i in range(n):
        g = [d_all[i, j] for j in nbrs[i][1:]]
        nq = [1 - 2 * np.arccos(min(abs(normals[i] @ normals[j]),
                                    1.0)) / np.pi for j in nbrs[i][1:]]
        cq = [curv[j] for j in nbrs[i]]
        out[i] = [np.mean(g), np.var(g, ddof=1), np.mean(nq), np.var(nq, ddof=1),
                  np.mean(cq), np.var(cq, ddof=1)]
    return out


@pytest.mark.parametrize("curvature", ["surface_variation", "quadric"])
def test_feature_maps_match_brute_force(curvature):
    pts = terrain_cloud(600, 1)
    fast = compute_maps(pts, neighbours=12, curvature=curvature).maps
    slow = brute_feature_maps(pts, 12, curvature)
    assert np.allclose(fast, slow, rtol=1e-6, atol=1e-9)


def test_feature_maps_are_translation_invariant_and_surface_variation_rotation_invariant():
    pts = terrain_cloud(400, 2)
    shift = np.array([120.0, -45.0, -200.0])
    R = Rotation.from_euler("z", 37, degrees=True).as_matrix()
    for curvature in ("surface_variation", "quadric"):
        a = compute_maps(pts, 20, curvature).maps
        assert np.allclose(a, compute_maps(pts + shift, 20, curvature).maps, rtol=1e-6, atol=1e-8)
    a = compute_maps(pts, 20).maps
    assert np.allclose(a, compute_maps(pts @ R.T + shift, 20).maps, rtol=1e-6, atol=1e-8)


def test_smallest_eigenpair_matches_eigh_also_where_eigenvalues_meet():
    rng = np.random.default_rng(7)
    R = Rotation.random(7, random_state=7).as_matrix()
    spectra = [(1e-4, 0.3, 1.0), (1e-7, 1e-5, 1.0), (0.0, 0.0, 2.0), (0.0, 1.0, 1.0),
               (0.5, 0.5, 0.5), (0.0, 0.0, 0.0), (1e-9, 1e-9, 1.0)]
    #   plane, nearly a line, exact line, disc, ball, point, line
    mats = [r @ np.diag(w) @ r.T for r, w in zip(R, spectra)]
    mats += [m @ m.T for m in rng.normal(0, 3, (200, 3, 3))]
    mats = np.array(mats)
    mats = (mats + mats.transpose(0, 2, 1)) / 2  # exactly symmetric
    rows, cols = np.triu_indices(3)
    low, vec = smallest_eigenpair(mats[:, rows, cols])
    assert np.array_equal(symmetric(mats[:, rows, cols]), mats)
    w, v = np.linalg.eigh(mats)
    scale = np.maximum(w[:, 2], 1e-300)
    assert np.all(np.abs(low - w[:, 0]) <= 1e-12 * scale + 1e-300)
    assert np.allclose(np.linalg.norm(vec, axis=1), 1.0)
    residual = np.linalg.norm(np.einsum("nij,nj->ni", mats, vec) - low[:, None] * vec, axis=1)
    assert np.all(residual <= 1e-8 * scale + 1e-300)  # an eigenvector, wherever the two meet
    apart = w[:, 1] - w[:, 0] > 1e-3 * scale  # where the smallest is alone: eigh's own, up to sign
    assert np.allclose(np.abs(np.einsum("ni,ni->n", vec[apart], v[apart, :, 0])), 1.0)


def test_bad_clouds_are_rejected():
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        feature_maps(np.zeros((10, 2)))
    with pytest.raises(ValueError, match="at least 3"):
        compute_maps(np.zeros((2, 3)))


@settings(max_examples=80, deadline=None)
@given(a=st.lists(st.floats(-5, 5, allow_nan=False), min_size=1, max_size=30),
       b=st.lists(st.floats(-5, 5, allow_nan=False), min_size=1, max_size=30))
def test_all_pairs_mean_equals_brute_force(a, b):
    x, y = np.array(a), np.array(b)
    brute = point_similarity(x[:, None], y[None, :]).mean()
    fast = all_pairs_mean(sort_map(x), sort_map(y))
    assert fast == pytest.approx(brute, rel=1e-9, abs=1e-9)


def test_nearest_similarity_matches_brute_force():
    rng = np.random.default_rng(3)
    fa = compute_maps(terrain_cloud(300, 4), 15)
    fb = compute_maps(terrain_cloud(250, 5), 15)
    S = nearest_similarity(fa, fb)
    def one_way(src, dst):
        out = np.zeros(6)
        for p, m in zip(src.points, src.maps):
            j = np.argmin(np.linalg.norm(dst.points - p, axis=1))
            larger = np.maximum(np.abs(m), np.abs(dst.maps[j]))
            out += 1 - np.abs(m - dst.maps[j]) / (larger + 2.220446049250313e-16)
        return out / len(src.points)
    assert np.allclose(S, np.minimum(one_way(fa, fb), one_way(fb, fa)), atol=1e-12)
    del rng


@settings(max_examples=60, deadline=None)
@given(n=st.integers(3, 120), seed=st.integers(0, 10_000), stretch=st.floats(0.05, 20.0))
def test_plan_grid_reads_what_its_definition_says(n, seed, stretch):
    """Brute force: a query reads the filled cell nearest its own (clipped) cell, and there
    the point nearest that cell's centre; within the grid, at most 2 sqrt(2) cells further
    in plan than the exact nearest point. Where that partner is further off in depth than
    in plan and than the spacing, the partner is the exact 3-D nearest instead."""
    rng = np.random.default_rng(seed)
    cloud = rng.normal(0, 10, (n, 3)) * [1.0, stretch, 0.2]
    grid = PlanGrid(cloud)
    queries = np.vstack([rng.uniform(-40, 40, (50, 3)) * [1.0, stretch, 0.2], cloud])
    queries[:10, 2] += 1e4  # far above the cloud: depth decides
    got = grid.plan_nearest(queries)
    gap = queries - cloud[got]
    deep = gap[:, 2] ** 2 > np.maximum(gap[:, 0] ** 2 + gap[:, 1] ** 2, grid.spacing ** 2)
    exact = np.linalg.norm(cloud[None] - queries[:, None], axis=2).argmin(axis=1)
    assert deep[:10].all()
    assert np.array_equal(grid.nearest(queries), np.where(deep, exact, got))
    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_euler("zyx", rng.uniform(-0.3, 0.3, 3)).as_matrix()
    pose[:3, 3] = rng.normal(0, 5, 3)
    back = np.linalg.inv(pose)  # random queries moved by a pose first (the cloud's own
    moved = queries[:50] @ back[:3, :3].T + back[:3, 3]  # extremes lie on cell edges)
    assert np.array_equal(grid.nearest(moved, pose), grid.nearest(queries[:50]))
    cell = np.floor((cloud[:, :2] - grid.origin) / grid.cell).astype(int)
    qi, qj = grid.cells(queries)
    for q, i, j, k in zip(queries, qi, qj, got):
        to_filled = np.hypot(cell[:, 0] - i, cell[:, 1] - j)
        assert to_filled[k] == pytest.approx(to_filled.min())  # ties: any nearest filled cell
        same = np.flatnonzero((cell == cell[k]).all(axis=1))
        centre = grid.origin + (cell[k] + 0.5) * grid.cell
        assert np.linalg.norm(cloud[same, :2] - centre, axis=1).min() == pytest.approx(
            np.linalg.norm(cloud[k, :2] - centre))
        end = grid.origin + np.array(grid.shape) * grid.cell
        inside = (grid.origin <= q[:2]).all() and (q[:2] < end).all()
        if inside:
            exact = np.linalg.norm(cloud[:, :2] - q[:2], axis=1).min()
            assert np.linalg.norm(cloud[k, :2] - q[:2]) <= exact + 2 * np.sqrt(2) * grid.cell + 1e-9


def awkward_cloud(rng: np.random.Generator, n: int, lattice: bool = True) -> np.ndarray:
    """A crop with what breaks a plan search: a steep wall, a hole, duplicate points, a
    stretched plan and, with `lattice`, points on a flat lattice (ties between distinct
    points)."""
    xy = rng.uniform(-20, 20, (n, 2)) * [1.0, rng.uniform(0.1, 3.0)]
    xy = xy[np.hypot(*(xy - [5.0, 0.0]).T) > 6.0]  # a hole
    z = 0.05 * xy[:, 0] + np.where(xy[:, 0] > 0, 15.0, 0.0) + rng.normal(0, 0.05, len(xy))
    cloud = np.column_stack([xy, z])  # a 15 m wall at x = 0
    grid = np.column_stack([np.mgrid[-8:8:2.0, -8:8:2.0].reshape(2, -1).T, np.full(64, 1.0)])
    return np.vstack([cloud, cloud[: len(cloud) // 3],  # duplicates
                      *((grid, grid[:9]) if lattice else ())])


@settings(max_examples=40, deadline=None)
@given(n=st.integers(20, 400), seed=st.integers(0, 10_000))
def test_bucket_search_is_the_brute_force_nearest_with_its_ties(n, seed):
    """Brute force: every query's partner is the lowest index at the least 3-D distance
    (np.argmin's), for queries on the cloud, beside it, across the wall, on the lattice's
    ties, far off in plan and far off in depth, and for queries moved by a pose; where the
    first bound sends a query to the KD-tree, a point as near."""
    rng = np.random.default_rng(seed)
    cloud = awkward_cloud(rng, n)
    queries = np.vstack([cloud, rng.uniform(-25, 25, (200, 3)) * [1.0, 1.0, 0.5],
                         np.column_stack([np.mgrid[-9:9:1.0, -9:9:1.0].reshape(2, -1).T,
                                          np.full(324, 1.0)]),  # equidistant lattice points
                         rng.uniform(-300, 300, (30, 3)),  # far off in plan
                         rng.uniform(-20, 20, (30, 3)) + [0.0, 0.0, 500.0]])  # far in depth
    d2 = ((queries[:, None] - cloud[None]) ** 2).sum(axis=2)
    want = d2.argmin(axis=1)
    got = BucketNearest(cloud).nearest(queries)
    rows = np.arange(len(queries))
    assert np.array_equal(d2[rows, got], d2[rows, want])  # where the KD-tree answers: as near
    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_euler("zyx", rng.uniform(-0.5, 0.5, 3)).as_matrix()
    pose[:3, 3] = rng.normal(0, 5, 3)
    back = np.linalg.inv(pose)
    moved = queries @ back[:3, :3].T + back[:3, 3]
    near = ((transform(pose, moved)[:, None] - cloud[None]) ** 2).sum(axis=2).argmin(axis=1)
    with mock.patch.object(nearest, "REACH", 10 ** 9):  # every query by the buckets
        index = BucketNearest(cloud)
        assert np.array_equal(index.nearest(queries), want)
        assert np.array_equal(index.nearest(moved, pose), near)


def test_exact_search_scores_as_the_kd_tree_to_1e9():
    """On seabed crops with a wall, a hole and duplicates, the exact search's S is the
    KD-tree's (the authors' search) to 1e-9, across depths and with a pose: where the two
    pick different duplicates of a point, those have the same features. (Not on a flat
    lattice: there a point ties with distinct ones, and duplicates' normal maps differ by
    the arccos of a dot product that rounds differently near 1, up to 1e-8 in N_mu.)"""
    rng = np.random.default_rng(3)
    a = awkward_cloud(rng, 3000, lattice=False)
    b = awkward_cloud(rng, 3000, lattice=False) + [3.0, -2.0, 0.5]
    fa, fb = compute_maps(a, 30), compute_maps(b, 30)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", 0.3).as_matrix()
    for other, pose in ((fb, None), (compute_maps(b + [0.0, 0.0, 40.0], 30), None), (fb, T)):
        tree = nearest_similarity(fa, other, TreeNearest(fa.points), TreeNearest(other.points),
                                  b_to_a=pose)
        exact = nearest_similarity(fa, other, nearest_index(fa.points, "exact"),
                                   nearest_index(other.points, "exact"), b_to_a=pose)
        assert np.abs(exact - tree).max() < 1e-9


@settings(max_examples=40, deadline=None)
@given(n=st.integers(1, 300), m=st.integers(1, 300), seed=st.integers(0, 10_000))
def test_mean_similarity_kernel_is_the_definition(n, m, seed):
    """The compiled sums against numpy from the definition, on maps with zeros and both
    signs."""
    rng = np.random.default_rng(seed)
    maps, other = rng.normal(size=(n, 6)), rng.normal(size=(m, 6))
    maps[rng.random((n, 6)) < 0.2] = 0.0
    other[rng.random((m, 6)) < 0.2] = 0.0
    partner = rng.integers(0, m, n)
    want = point_similarity(maps, other[partner]).mean(axis=0)
    assert np.allclose(_mean_similarity(maps, other, partner, EPS), want, rtol=0, atol=1e-12)


def test_grid_search_scores_seabed_crops_as_the_exact_nearest_does():
    """On overlapping terrain crops the grid's S is the exact search's to 0.01 a map."""
    a, b = terrain_cloud(3000, 4), terrain_cloud(3000, 5) + [8.0, -5.0, 0.0]
    fa, fb = compute_maps(a, 30), compute_maps(b, 30)
    exact = nearest_similarity(fa, fb)
    grid = nearest_similarity(fa, fb, nearest_index(a, "grid"), nearest_index(b, "grid"))
    assert np.abs(grid - exact).max() < 0.01
    assert not np.array_equal(grid, exact)  # a different search, not the same one twice
    deeper = b + [0.0, 0.0, 40.0]  # the crops at different depths: depth decides each partner
    fd = compute_maps(deeper, 30)
    assert np.array_equal(nearest_similarity(fa, fd, nearest_index(a), nearest_index(deeper)),
                          nearest_similarity(fa, fd))
    assert similarity(a, b,
                      PcssConfig(neighbours=30, nearest_search="exact")).S == pytest.approx(exact)
    assert similarity(a, b, PcssConfig(neighbours=30)).S == pytest.approx(grid)


def test_similarity_api_same_place_scores_higher():
    a = terrain_cloud(2000, 6)
    same = a + np.random.default_rng(7).normal(0, 0.01, a.shape)
    other = terrain_cloud(2000, 8, size=40.0)
    other[:, 2] = 3 * np.sin(other[:, 1] / 2)  # another kind of seabed
    cfg = PcssConfig(neighbours=30)
    s_same, s_other = similarity(a, same, cfg), similarity(a, other, cfg)
    assert s_same.gamma > s_other.gamma
    assert s_same.gamma == pytest.approx(s_same.S.sum())
    assert 0 <= s_same["N_mu"] <= 1
    ap = similarity(a, same, PcssConfig(neighbours=30, pairing="all_pairs"))
    assert ap.gamma <= 6.0


def _keyframes(n: int, spacing: float = 10.0) -> list[Keyframe]:
    out = []
    for k in range(n):
        pose = np.eye(4)
        pose[0, 3] = spacing * (k % 10)
        out.append(Keyframe(id=k, ping=100 * k, pose=pose,
                            points=terrain_cloud(300, 100 + k) + [pose[0, 3], 0, 0],
                            crop_rows=np.arange(300 * k, 300 * (k + 1))))  # its own 300 soundings
    return out


def test_detector_excludes_recent_and_gates_by_distance():
    kfs = _keyframes(20)
    feats = [compute_maps(k.points, 10) for k in kfs]
    cfg = PcssConfig(neighbours=10, exclude_recent_pings=500, gate_sigmas=1.0, retrieval_top_k=0)
    pairs = detect(kfs, feats, cfg, gate_sigma_m=lambda ids, q: np.ones(len(ids)), half_size_m=5.0)
    for p in pairs:
        assert kfs[p.query].ping - kfs[p.match].ping >= 500
        assert p.dr_distance_m <= np.sqrt(2) * 5.0 + 1.0
        assert p.is_loop == (p.similarity.gamma > cfg.score_threshold)
    assert pairs  # keyframes 10 apart revisit the same x
    ungated = detect(kfs, feats, cfg.model_copy(update={"gating": False}), lambda ids,
                     q: np.ones(len(ids)), 5.0)
    assert len(ungated) > len(pairs)


def test_descriptor_retrieval_returns_the_nearest_descriptors_and_the_exact_score():
    kfs = _keyframes(60)
    feats = [compute_maps(k.points, 10) for k in kfs]
    cfg = PcssConfig(neighbours=10, exclude_recent_pings=0, gating=False, retrieval="descriptor",
                     retrieval_top_k=5)
    search = CandidateSearch(np.array([k.ping for k in kfs]), feats, cfg, 5.0)
    xy = np.array([k.position[:2] for k in kfs])
    top = [search(q, xy, lambda ids: np.zeros(len(ids)))[0] for q in range(60)][-1]
    table = np.array([descriptor(f.maps) for f in feats])
    scale = table.std(axis=0) + 1e-12
    dist = np.linalg.norm((table[:59] - table[59]) / scale, axis=1)
    assert set(top) == set(np.argsort(dist)[:5])
    full = detect(kfs, feats, cfg.model_copy(update={"retrieval_top_k": 0}), lambda ids,
                  q: np.zeros(len(ids)), 5.0)
    top_k = detect(kfs, feats, cfg, lambda ids, q: np.zeros(len(ids)), 5.0)
    assert len(top_k) < len(full)
    exact = {(p.query, p.match): p.similarity.gamma for p in full}
    assert all(exact[(p.query, p.match)] == p.similarity.gamma for p in top_k)


def test_position_retrieval_keeps_the_k_candidates_using_least_of_their_gate():
    kfs = _keyframes(40, spacing=3.0)
    feats = [compute_maps(k.points, 10) for k in kfs]
    cfg = PcssConfig(neighbours=10, exclude_recent_pings=300, retrieval_top_k=4)
    def sigma(ids, q):
        return 0.1 * (kfs[q].ping - np.array([kfs[i].ping for i in ids])) / 100

    search = CandidateSearch(np.array([k.ping for k in kfs]), feats, cfg, 5.0)
    xy = np.array([k.position[:2] for k in kfs])
    for q in range(40):
        brute = []  # slow version: every earlier keyframe, its gate, sorted by the fraction used
        for i in range(q):
            if kfs[q].ping - kfs[i].ping < 300:
                continue
            used = np.linalg.norm(kfs[i].position[:2] - kfs[q].position[:2]) / (
                np.sqrt(2) * 5.0 + 3.0 * sigma([i], q)[0])
            if used <= 1.0:
                brute.append((used, i))
        ids, gate = search(q, xy, lambda ids: sigma(ids, q))
        assert list(ids) == sorted(i for _, i in sorted(brute)[:4])
        assert np.allclose(gate, np.sqrt(2) * 5.0 + 3.0 * sigma(ids, q))


def test_the_reach_leaves_out_of_the_top_k_those_whose_crops_share_no_ground():
    """Wide gates (sigma 10 m, crops 5 m): the top 4 by gate use, then only those within
    the reach; the budget is not refilled from further down the ranking."""
    kfs = _keyframes(40, spacing=3.0)
    feats = [compute_maps(k.points, 10) for k in kfs]
    cfg = PcssConfig(neighbours=10, exclude_recent_pings=300, retrieval_top_k=4)
    xy = np.array([k.position[:2] for k in kfs])
    def sigma(ids):
        return np.full(len(ids), 10.0)

    pings = np.array([k.ping for k in kfs])
    wide = CandidateSearch(pings, feats, cfg, 5.0)
    near = CandidateSearch(pings, feats, cfg, 5.0, reach_m=8.0)
    cut = 0
    for q in range(40):
        ids, gate = wide(q, xy, sigma)
        keep = np.linalg.norm(xy[ids] - xy[q], axis=1) <= 8.0
        got, got_gate = near(q, xy, sigma)
        assert list(got) == list(ids[keep]) and np.array_equal(got_gate, gate[keep])
        cut += int((~keep).sum())
    assert cut  # some of the top 4 were past the reach


def test_the_reach_is_where_two_crops_stop_sharing_ground_and_only_for_the_nearest_pairing():
    assert overlap_reach_m(SubmapConfig(keyframe_spacing_m=5.0,
                                        crop_half_size_m=10.0)) == pytest.approx(20 * np.sqrt(2))
    assert overlap_reach_m(SubmapConfig(keyframe_spacing_m=5.0, crop_half_size_m=10.0,
                                        crop="cylinder")) == 20.0
    assert LoopDetector(PcssConfig(), half_size_m=10.0, reach_m=28.0).reach_m == 28.0
    assert LoopDetector(PcssConfig(pairing="all_pairs"), half_size_m=10.0,
                        reach_m=28.0).reach_m == np.inf


def test_parallel_scoring_is_identical_to_serial_and_transforms_like_moving_the_points():
    kfs = _keyframes(30)
    feats = [compute_maps(k.points, 10) for k in kfs]
    cfg = PcssConfig(neighbours=10, exclude_recent_pings=0, gating=False, retrieval_top_k=0)
    serial = detect(kfs, feats, cfg, lambda ids, q: np.zeros(len(ids)), 5.0)
    with executor(ComputeConfig(executor="processes", workers=2)) as pool:
        parallel = detect(kfs, feats, cfg, lambda ids, q: np.zeros(len(ids)), 5.0, pool=pool)
    assert len(serial) == len(parallel) == 30 * 29 // 2
    assert all((a.query, a.match) == (b.query, b.match) and np.array_equal(a.similarity.S,
                                                                           b.similarity.S)
               for a, b in zip(serial, parallel))
    pairs = np.array([[0, 5], [3, 17], [5, 29]])
    T = np.tile(np.eye(4), (30, 1, 1))
    T[:, :3, :3] = Rotation.from_euler("z", np.linspace(-20, 20, 30)[:, None],
                                       degrees=True).as_matrix()
    T[:, :3, 3] = np.random.default_rng(1).normal(0, 4, (30, 3))
    moved = [FeatureMaps(points=f.points @ t[:3, :3].T + t[:3, 3], maps=f.maps) for f,
             t in zip(feats, T)]
    exact = cfg.model_copy(update={"nearest_search": "exact"})
    assert np.allclose(score_pairs(pairs, feats, exact, SerialExecutor(), transform=T, per_block=2),
                       [nearest_similarity(moved[i], moved[j]) for i, j in pairs], rtol=0,
                       atol=1e-12)
    # the grid stays in its keyframe's frame: the other crop is moved into it
    expect = [nearest_similarity(feats[i], feats[j], nearest_index(feats[i].points),
                                 nearest_index(feats[j].points), b_to_a=np.linalg.inv(T[i]) @ T[j])
              for i, j in pairs]
    assert np.array_equal(score_pairs(pairs, feats, cfg, SerialExecutor(), transform=T,
                                      per_block=2),
                          np.array(expect))


@settings(max_examples=60, deadline=None)
@given(a=st.lists(st.integers(-3, 3), min_size=1, max_size=40),
       b=st.lists(st.integers(-3, 3), min_size=1, max_size=40))
def test_all_pairs_mean_is_exact_with_ties_and_zeros(a, b):
    x, y = np.array(a, dtype=float) / 2, np.array(b, dtype=float) / 2
    brute = point_similarity(x[:, None], y[None, :]).mean()
    assert all_pairs_mean(sort_map(x), sort_map(y)) == pytest.approx(brute, rel=1e-12, abs=1e-12)


def test_public_feature_maps_uses_the_config():
    pts = terrain_cloud(300, 9)
    from bathyslam.pcss import feature_maps as public

    assert np.array_equal(public(pts).maps, compute_maps(pts, 100, "surface_variation").maps)
    quad = public(pts, PcssConfig(neighbours=20, curvature="quadric"))
    assert np.array_equal(quad.maps, compute_maps(pts, 20, "quadric").maps)


def test_a_process_that_paired_clouds_can_still_fork_workers():
    """pykdtree's OpenMP: a parent that ran a thread team makes forked workers hang."""
    code = ("import numpy as np\n"
            "from concurrent.futures import ProcessPoolExecutor\n"
            "from bathyslam.pcss.features import FeatureMaps\n"
            "from bathyslam.pcss.similarity import nearest_similarity\n"
            "def pair(seed):\n"
            "    r = np.random.default_rng(seed)\n"
            "    a, b = (FeatureMaps(points=r.random((20000, 3)), maps=r.random((20000, 6))) for _ "
            "in 'ab')\n"
            "    return float(nearest_similarity(a, b).sum())\n"
            "if __name__ == '__main__':\n"
            "    first = pair(0)\n"
            "    with ProcessPoolExecutor(2) as pool:\n"
            "        assert list(pool.map(pair, [0, 0])) == [first, first]\n")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=30,
                   env={**os.environ, "OMP_NUM_THREADS": "2"})

"""The plan buckets' exact 3-D kNN against a brute-force sort by (distance, index), on
clouds made to break a plan search: duplicates, cliffs, holes, stacked layers, lattices."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bathyslam.pcss.buckets import PlanBuckets


def brute_knn(points: np.ndarray, k: int) -> np.ndarray:
    """Each point's k nearest points by squared distance, ties to the lower index."""
    d = ((points[:, None, :] - points[None, :, :]) ** 2).sum(axis=2)
    index = np.broadcast_to(np.arange(len(points)), d.shape)
    return np.lexsort((index, d), axis=1)[:, :k]


def in_cloud_order(buckets: PlanBuckets, rows: np.ndarray) -> np.ndarray:
    """`knn`'s rows (cell order, sorted positions) as point indices, row i for point i."""
    out = np.empty_like(rows)
    out[buckets.order] = buckets.order[rows]
    return out


def cloud(kind: str, n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    xy = rng.uniform(0, 60, (n, 2))
    if kind == "flat":
        z = rng.normal(0, 0.1, n)
    elif kind == "cliff":  # a 40 m wall: plan neighbours across it are far in 3-D
        z = np.where(xy[:, 0] > 30, 40.0, 0.0) + rng.normal(0, 0.2, n)
    elif kind == "steep":  # a 70 deg slope
        z = 2.75 * xy[:, 0]
    elif kind == "layers":  # two layers 3 m apart over the same plan
        z = rng.integers(0, 2, n) * 3.0
    elif kind == "holes":  # a swath with its middle and a corner missing
        keep = (np.abs(xy[:, 1] - 30) > 12) & ~((xy[:, 0] < 15) & (xy[:, 1] < 15))
        xy = xy[keep]
        z = np.sin(xy[:, 0] / 5)
    elif kind == "duplicates":  # a third of the points repeated, and a grid of ties
        z = rng.normal(0, 1, n)
        pts = np.column_stack([xy, z])
        pts[rng.integers(0, n, n // 3)] = pts[rng.integers(0, n, n // 3)]
        return pts
    elif kind == "lattice":  # every distance tied many times over
        g = np.arange(int(np.sqrt(n)))
        xy = np.array(np.meshgrid(g, g)).reshape(2, -1).T.astype(float)
        z = np.zeros(len(xy))
    return np.column_stack([xy, z])


KINDS = ["flat", "cliff", "steep", "layers", "holes", "duplicates", "lattice"]


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("k", [1, 7, 40])
def test_knn_is_the_brute_force_set_with_itself_first(kind, k):
    pts = cloud(kind, 600, KINDS.index(kind))
    buckets = PlanBuckets.of(pts, k)
    d2, rows = buckets.knn(k)
    ids = in_cloud_order(buckets, rows)
    want = brute_knn(pts, k)
    assert all(set(a) == set(b) for a, b in zip(ids, want))
    # itself first, unless more than k points share its place (then one of them, same maps)
    first = ids[:, 0]
    assert np.all((first == np.arange(len(pts))) | (np.abs(pts[first] - pts).sum(axis=1) == 0))
    dist = np.empty_like(d2)
    dist[buckets.order] = d2
    assert np.allclose(dist, ((pts[ids] - pts[:, None]) ** 2).sum(axis=2), rtol=0, atol=1e-12)


@settings(max_examples=60, deadline=None)
@given(n=st.integers(1, 120), k=st.integers(1, 30), seed=st.integers(0, 10_000),
       spread=st.sampled_from([0.0, 0.01, 1.0, 50.0]), grid=st.booleans())
def test_knn_on_random_clouds(n, k, seed, spread, grid):
    rng = np.random.default_rng(seed)
    pts = rng.uniform(0, 10, (n, 3)) * np.array([1.0, rng.uniform(0, 3), spread])
    if grid:
        pts = np.round(pts)
    k = min(k, n)
    buckets = PlanBuckets.of(pts, k)
    ids = in_cloud_order(buckets, buckets.knn(k)[1])
    assert all(set(a) == set(b) for a, b in zip(ids, brute_knn(pts, k)))


def test_bad_clouds_are_refused():
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        PlanBuckets.of(np.zeros((0, 3)))
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        PlanBuckets.of(np.zeros((5, 2)))

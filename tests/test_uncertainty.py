"""The gate's sigma bound against a brute-force shortest path over every chain."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from bathyslam.uncertainty import RelativeSigma


def brute_force(n: int, loops: list[tuple[int, int, float]], dr, base: int) -> np.ndarray:
    """Floyd-Warshall over all n keyframes: DR between any two, plus the loops."""
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    D = dr(np.minimum(i, j).ravel(), np.maximum(i, j).ravel()).reshape(n, n)
    for a, b, s in loops:
        D[a, b] = D[b, a] = min(D[a, b], s)
    for k in range(n):
        D = np.minimum(D, D[:, k:k + 1] + D[k:k + 1, :])
    return D[base]


loops_strategy = st.lists(st.tuples(st.integers(0, 29), st.integers(0, 29),
                                    st.floats(0.0, 5.0)), max_size=8)


@settings(max_examples=60, deadline=None)
@given(loops=loops_strategy, base=st.integers(0, 29))
def test_equals_the_shortest_chain_when_dr_sigma_adds_up(loops, base):
    """A DR sigma linear in distance (a scale error): chains through consecutive loop ends
    are as short as any, so the bound is the exact shortest path."""
    def dr(a, b):
        return 2.0 * np.abs(b - a).astype(float)

    bound = RelativeSigma(dr)
    kept = [(min(a, b), max(a, b), s) for a, b, s in loops if a != b]
    for a, b, s in kept:
        bound.add_loop(a, b, s)
    assert np.allclose(bound.from_keyframe(base, 30), brute_force(30, kept, dr, base))


@settings(max_examples=60, deadline=None)
@given(loops=loops_strategy, base=st.integers(0, 29))
def test_never_below_the_shortest_chain_nor_above_dead_reckoning(loops, base):
    """A DR sigma growing like a random walk: the bound stays between the exact shortest
    path (chains along the track are summed, which can only lengthen them) and DR alone."""
    def dr(a, b):
        return 3.0 * np.sqrt(np.abs(b - a))

    bound = RelativeSigma(dr)
    kept = [(min(a, b), max(a, b), s) for a, b, s in loops if a != b]
    for a, b, s in kept:
        bound.add_loop(a, b, s)
    got = bound.from_keyframe(base, 30)
    ks = np.arange(30)
    assert np.all(got >= brute_force(30, kept, dr, base) - 1e-9)
    assert np.all(got <= dr(np.minimum(ks, base), np.maximum(ks, base)) + 1e-9)
    assert got[base] == 0.0

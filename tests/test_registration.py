"""Loop verification: coarse height-grid search, ICP back ends, checks and covariance."""

from __future__ import annotations

import numpy as np
import pytest

from bathyslam import registration
from bathyslam.config import VerificationConfig
from bathyslam.geometry import euler_to_matrix, make_poses, transform
from bathyslam.registration import (LoopVerifier, PlacedCrop, _voxels, coarse_offset, masked_ncc,
                                    overlapping, verify)

D = 100.0  # crop half-size


def terrain(seed: int, flat: bool = False):
    """A smooth random height field (m) of 12 sinusoids, or a nearly flat one."""
    rng = np.random.default_rng(seed)
    k = rng.uniform(2 * np.pi / 80, 2 * np.pi / 15, 12)
    ang, ph = rng.uniform(0, np.pi, 12), rng.uniform(0, 2 * np.pi, 12)
    amp = 0.02 if flat else 1.5

    def h(x, y):
        return amp * np.sum(np.sin(k * (np.cos(ang) * x[:, None] + np.sin(ang) * y[:, None]) + ph),
                            axis=1) - 200.0
    return h


def crop_points(h, centre, seed: int, n: int = 12000, noise: float = 0.05) -> np.ndarray:
    rng = np.random.default_rng(seed)
    xy = centre + rng.uniform(-D, D, (n, 2))
    return np.column_stack([xy, h(xy[:, 0], xy[:, 1]) + rng.normal(0, noise, n)])


def pose(x, y, yaw_deg, z=-140.0):
    return make_poses(euler_to_matrix(0.01, -0.02, np.radians(yaw_deg)), np.array([x, y, z]))


def scenario(h, dr_error=(8.0, -5.0, 0.5)):
    """Target crop at keyframe i, source crop at j seen through a DR error at j."""
    pose_i, true_j = pose(0, 0, 10), pose(40, 25, 100)
    target = crop_points(h, np.array([0.0, 0.0]), 1)
    source_true = crop_points(h, np.array([40.0, 25.0]), 2)
    dx, dy, dyaw = dr_error
    err = make_poses(euler_to_matrix(0.0, 0.0, np.radians(dyaw)), np.array([dx, dy, 0.3]))
    dr_j = err @ true_j
    source_dr = transform(dr_j @ np.linalg.inv(true_j), source_true)
    return target, source_dr, pose_i, dr_j, np.linalg.solve(pose_i, true_j)


@pytest.mark.parametrize("lags", [None, ((-2, 3), (1, 4)), ((-20, 20), (-1, 1)), ((3, 9), (0, 0))])
@pytest.mark.parametrize("mov_shape", [(5, 6), (3, 8)])
def test_masked_ncc_matches_brute_force(mov_shape, lags):
    rng = np.random.default_rng(0)
    ref, mov = rng.normal(size=(5, 6)), rng.normal(size=mov_shape)
    rm, mm = (rng.random((5, 6)) > 0.3).astype(float), (rng.random(mov_shape) > 0.3).astype(float)
    ncc, n, dz = masked_ncc(ref, rm, mov, mm, lags=lags)
    (lo0, hi0), (lo1, hi1) = overlapping((5, 6), mov_shape, lags)
    assert ncc.shape == n.shape == dz.shape == (max(hi0 - lo0 + 1, 0), max(hi1 - lo1 + 1, 0))
    assert lo0 >= -(mov_shape[0] - 1) and hi0 <= 4  # only shifts that can overlap
    for k in range(ncc.shape[0]):
        for m in range(ncc.shape[1]):
            sx, sy = lo0 + k, lo1 + m
            a, b = [], []
            for x in range(5):
                for y in range(6):
                    u, v = x - sx, y - sy
                    if 0 <= u < mov_shape[0] and 0 <= v < mov_shape[1] and rm[x, y] and mm[u, v]:
                        a.append(ref[x, y])
                        b.append(mov[u, v])
            assert n[k, m] == len(a)
            if len(a) >= 2 and np.std(a) > 0 and np.std(b) > 0:
                assert ncc[k, m] == pytest.approx(np.corrcoef(a, b)[0, 1], abs=1e-9)
                assert dz[k, m] == pytest.approx(np.mean(a) - np.mean(b), abs=1e-9)


def test_coarse_offset_recovers_a_shift():
    h = terrain(5)
    target = crop_points(h, np.array([0.0, 0.0]), 1)
    source = crop_points(h, np.array([30.0, -10.0]), 2) - np.array([17.0, -9.0, 0.4])
    shift, ncc = coarse_offset(target, source, 2.0, 40.0, 0.3)
    assert np.allclose(shift, [17.0, -9.0, 0.4], atol=[1.01, 1.01, 0.1]) and ncc > 0.9
    assert coarse_offset(target, source + [500.0, 0, 0], 2.0, 40.0, 0.3) is None


@pytest.mark.parametrize("method", ["small_gicp", "open3d_gicp", "kiss_icp"])
def test_verify_corrects_the_dr_error_with_each_back_end(method):
    target, source, pose_i, dr_j, T_true = scenario(terrain(5))
    cfg = VerificationConfig(method=method)
    v = verify(PlacedCrop.from_world(target, pose_i), PlacedCrop.from_world(source, dr_j), 30.0,
               cfg=cfg, half_size_m=D)
    assert v.accepted, v.reason
    err = np.linalg.solve(T_true, v.T)
    assert np.linalg.norm(err[:3, 3]) < 0.3
    assert v.correction_m > 5.0 and v.degenerate == 0
    assert v.overlap > 0.5 and v.rmse_m < 0.2
    sig = np.sqrt(np.diag(v.covariance))
    assert np.all(sig > 0) and np.all(sig[3:] < 1.0)


def test_icp_rounds_stop_at_the_convergence_step(monkeypatch):
    """Each small_gicp round ends once an iteration moves the source less than
    convergence_frac d (here 1 cm), and the result stays within 1 mm of a 1 mm step's."""
    import small_gicp

    target, source, pose_i, dr_j, T_true = scenario(terrain(5), dr_error=(8.0, -5.0, 2.0))
    crops = PlacedCrop.from_world(target, pose_i), PlacedCrop.from_world(source, dr_j)
    steps, align = [], small_gicp.align

    def recording(*args, **kwargs):
        steps.append(kwargs["translation_epsilon"])
        return align(*args, **kwargs)

    monkeypatch.setattr(small_gicp, "align", recording)
    T = {frac: verify(*crops, 30.0, cfg=VerificationConfig(convergence_frac=frac),
                      half_size_m=D).T for frac in (1e-5, 1e-4)}
    assert steps == pytest.approx([1e-3, 1e-3, 1e-2, 1e-2])  # two rounds each
    assert np.linalg.norm(np.linalg.solve(T[1e-5], T[1e-4])[:3, 3]) < 1e-3
    assert np.linalg.norm(np.linalg.solve(T_true, T[1e-4])[:3, 3]) < 0.05


def test_flat_seabed_inflates_the_unobservable_directions():
    target, source, pose_i, dr_j, _ = scenario(terrain(5, flat=True), dr_error=(1.0, -1.0, 0.2))
    cfg = VerificationConfig(min_coarse_ncc=-1.0)
    v = verify(PlacedCrop.from_world(target, pose_i), PlacedCrop.from_world(source, dr_j), 30.0,
               cfg=cfg, half_size_m=D)
    assert v.accepted and v.degenerate >= 2
    # the weak directions are x, y (and yaw) in the world: horizontal sigma is huge, depth is not
    C = v.covariance[3:, 3:]
    R = dr_j[:3, :3]
    Cw = R @ C @ R.T
    assert np.sqrt(Cw[0, 0]) > 100 and np.sqrt(Cw[1, 1]) > 100 and np.sqrt(Cw[2, 2]) < 1.0


def test_unrelated_crops_are_rejected():
    target, _, pose_i, dr_j, _ = scenario(terrain(5))
    other = crop_points(terrain(9), dr_j[:2, 3], 3)
    v = verify(PlacedCrop.from_world(target, pose_i), PlacedCrop.from_world(other, dr_j), 30.0,
               cfg=VerificationConfig(), half_size_m=D)
    assert not v.accepted and v.reason.split(":")[0] in ("coarse", "icp")
    assert np.all(np.isnan(v.covariance))


def test_crops_sharing_too_few_voxels_are_rejected_before_icp(monkeypatch):
    """Height grids that correlate (NCC is blind to a scaled relief) but surfaces that share
    few voxels: rejected at the coarse offset without ICP, which rejects them too."""
    h = terrain(5)
    pose_i, pose_j = pose(0, 0, 10), pose(60, 20, 100)
    target = crop_points(h, np.array([0.0, 0.0]), 1)
    source = crop_points(h, np.array([60.0, 20.0]), 2)
    source[:, 2] = (source[:, 2] + 200.0) * 10 - 200.0
    crops = PlacedCrop.from_world(target, pose_i), PlacedCrop.from_world(source, pose_j)
    calls = []
    monkeypatch.setattr(registration, "fine_register",
                        lambda *a, _run=registration.fine_register,
                        **k: calls.append(1) or _run(*a, **k))
    v = verify(*crops, 30.0, cfg=VerificationConfig(), half_size_m=D)
    assert not v.accepted and v.reason.startswith("coarse: overlap") and not calls
    assert np.all(np.isnan(v.covariance))
    ran = verify(*crops, 30.0, cfg=VerificationConfig(overlap_slack=1.0), half_size_m=D)
    assert calls and not ran.accepted and ran.reason.startswith("icp: overlap")


def test_a_round_that_slides_the_crops_apart_ends_icp(monkeypatch):
    """After each round but the last, the clouds must still share min_overlap less the slack:
    a round that slides the source 150 m off ends ICP before the next (finer, dearer) round."""
    target, source, pose_i, dr_j, _ = scenario(terrain(5))
    calls = []

    def slide(*a, _run=registration.fine_register, **k):
        calls.append(1)
        T = _run(*a, **k).copy()
        T[0, 3] += 150.0 if len(calls) == 1 else 0.0
        return T

    monkeypatch.setattr(registration, "fine_register", slide)
    crops = PlacedCrop.from_world(target, pose_i), PlacedCrop.from_world(source, dr_j)
    v = verify(*crops, 30.0, cfg=VerificationConfig(), half_size_m=D)
    assert not v.accepted and v.reason.startswith("icp round 1: overlap 0.") and len(calls) == 1
    calls.clear()
    ran = verify(*crops, 30.0, cfg=VerificationConfig(overlap_slack=1.0), half_size_m=D)
    assert len(calls) == 2 and not ran.accepted and ran.reason.startswith("icp: overlap")


def test_voxel_keys_are_the_occupied_voxels():
    """`_voxels` (one integer key per voxel) gives the voxel sets a loop over points does."""
    rng = np.random.default_rng(3)
    a = rng.uniform(-150, 150, (3000, 3)) * [1, 1, 0.05]
    b = a[:1500] + rng.normal(0, 3, (1500, 3))
    ka, kb = _voxels(a, b, 5.0)
    sa, sb = ({tuple(v) for v in np.floor(c / 5.0).astype(int)} for c in (a, b))
    assert (len(ka), len(kb)) == (len(sa), len(sb))
    assert len(np.intersect1d(ka, kb, assume_unique=True)) == len(sa & sb)


def _candidates(queries, matches):
    """Candidates with a gate of 1 m: the distance given `select` is the share of it used."""
    from bathyslam.candidates import Candidate

    return [Candidate(query=q, match=m, gate_m=1.0) for q, m in zip(queries, matches)]


@pytest.mark.parametrize("cap", [0, 1, 3])
def test_select_keeps_per_query_the_proposals_using_least_of_their_gate(cap):
    rng = np.random.default_rng(cap)
    queries = rng.integers(0, 5, 40).tolist()
    used = rng.random(40).tolist()
    verifier = LoopVerifier(VerificationConfig(max_per_query=cap), half_size_m=10.0,
                            crop_of=lambda k: np.zeros((0, 3)))
    chosen = verifier.select(_candidates(queries, [100 * q for q in queries]), used)
    brute = []  # slow version: for each proposal, count its query's proposals ranked before it
    for n, q in enumerate(queries):
        before = sum(1 for m, p in enumerate(queries) if p == q and (used[m], m) < (used[n], n))
        if cap == 0 or before < cap:
            brute.append(n)
    assert chosen == brute


@pytest.mark.parametrize("per_pass,cap", [(1, 0), (2, 0), (1, 2), (2, 3)])
def test_select_keeps_per_pass_the_proposals_using_least_of_their_gate(per_pass, cap):
    rng = np.random.default_rng(10 * per_pass + cap)
    queries = rng.integers(0, 4, 60).tolist()
    matches = rng.integers(0, 40, 60).tolist()
    used = rng.random(60).tolist()
    r = 6  # keyframes of a pass
    verifier = LoopVerifier(VerificationConfig(max_per_query=cap, per_pass=per_pass),
                            half_size_m=10.0, crop_of=lambda k: np.zeros((0, 3)), pass_keyframes=r)
    chosen = set(verifier.select(_candidates(queries, matches), used))

    def before(m, n):  # m ranks before n in n's query
        return queries[m] == queries[n] and (used[m], m) < (used[n], n)

    for n in range(60):
        same_pass = [m for m in chosen if before(m, n) and abs(matches[m] - matches[n]) < r]
        ahead = sum(1 for m in chosen if before(m, n))
        if n in chosen:  # chosen: its pass had room, and so had its query
            assert len(same_pass) < per_pass and (cap == 0 or ahead < cap)
        else:  # left out: its pass or its query was full
            assert len(same_pass) >= per_pass or (cap and ahead >= cap)


def test_verifier_refuses_an_unresolved_auto_cap():
    with pytest.raises(ValueError, match="resolved"):
        LoopVerifier(VerificationConfig(), half_size_m=10.0, crop_of=lambda k: np.zeros((0, 3)))

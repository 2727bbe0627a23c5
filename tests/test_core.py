"""The SLAM core on its own: a stub detector and verifier (the `window` protocols) drive
`SlamCore` over a small drifted loop, with no survey, features or registration."""

import numpy as np

from bathyslam.absolute import NO_ABSOLUTE
from bathyslam.config import GraphConfig
from bathyslam.core import SlamCore
from bathyslam.graph import Edge, PoseGraph
from bathyslam.odometry import Odometry
from bathyslam.pcss.similarity import Similarity
from bathyslam.registration import Request, Verification
from bathyslam.submaps import Keyframe
from bathyslam.candidates import Candidate

HALF = 20.0  # the crops' half size (m)


def _pose(x: float, y: float, yaw: float = 0.0) -> np.ndarray:
    T = np.eye(4)
    c, s = np.cos(yaw), np.sin(yaw)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:2, 3] = x, y
    return T


class StubDetector:
    """Proposes the pairs given, with the Gammas given, whatever the estimate."""

    half_size_m, threshold = HALF, 2.95

    def __init__(self, gammas: dict[tuple[int, int], float]) -> None:
        self.gammas = gammas
        self.scored: list[tuple[int, int]] = []

    def add_keyframes(self, keyframes, pool=None, progress=None):
        return []

    def candidates(self, q, xy, sigma_m):
        ids = np.array(sorted(i for i, j in self.gammas if j == q), dtype=np.int64)
        return ids, np.sqrt(2) * HALF + 3.0 * sigma_m(ids)

    def beyond(self, q, xy, sigma_m, *, sigmas, limit):
        return np.zeros(0, dtype=np.int64), np.zeros(0)

    def score(self, pairs, pool=None, transform=None):
        self.scored += [(int(i), int(j)) for i, j in pairs]
        return [Similarity(gamma=self.gammas[int(i), int(j)], S=np.zeros(6)) for i, j in pairs]


class StubVerifier:
    """Registers every loop it is asked to: the true relative pose, tight."""

    def __init__(self, truth: np.ndarray) -> None:
        self.truth = truth
        self.requests: list[Request] = []

    def select(self, candidates: list[Candidate], distance_m) -> list[int]:
        return list(range(len(candidates)))

    def verify(self, requests, *, poses, pool):
        self.requests += requests
        cov = np.diag([1e-6] * 3 + [1e-4] * 3)
        return [Verification(accepted=True, reason="accepted",
                             T=np.linalg.inv(self.truth[r.match]) @ self.truth[r.query],
                             covariance=cov, overlap=1.0, fitness=1.0, rmse_m=0.0,
                             correction_m=0.0, degenerate=0, seconds=0.0) for r in requests]


def test_the_core_closes_a_stub_loop_and_judges_every_candidate():
    # a square of 8 keyframes, 50 m apart; DR's odometry turns 2 deg too much at each corner
    truth = np.array([_pose(*xy) for xy in [(0, 0), (50, 0), (100, 0), (100, 50), (100, 100),
                                            (50, 100), (0, 100), (0, 50)]])
    truth[:, :3, :3] = np.eye(3)
    steps = [np.linalg.inv(truth[k]) @ truth[k + 1] for k in range(7)]
    bias = _pose(0, 0, np.radians(2))
    dr = [truth[0]]
    for k, T in enumerate(steps):
        dr.append(dr[-1] @ (bias @ T if k in (2, 4) else T))
    dr = np.array(dr)
    edges = tuple(Edge(k, k + 1, np.linalg.inv(dr[k]) @ dr[k + 1],
                       np.diag([1e-4] * 3 + [0.25] * 3)) for k in range(7))
    odometry = Odometry(poses=dr, edges=edges, absolute=NO_ABSOLUTE,
                        sigma_m=lambda a, b: 0.5 * np.sqrt(np.abs(np.asarray(b) - np.asarray(a))))
    detector = StubDetector({(0, 7): 5.0, (1, 6): 1.0, (0, 6): 4.0})
    verifier = StubVerifier(truth)
    graph = PoseGraph.from_config(GraphConfig(batch="none", lone_loops="keep"),
                                  support_keyframes=0)
    core = SlamCore(detector=detector, verifier=verifier, graph=graph, odometry=odometry,
                    window=4)
    keyframes = [Keyframe(id=k, ping=10 * k, pose=dr[k], points=np.zeros((1, 3)),
                          crop_rows=np.zeros(1, dtype=np.int64)) for k in range(8)]
    result = core.run(keyframes)

    assert result.windows == 2
    assert sorted(detector.scored) == [(0, 6), (0, 7), (1, 6)]
    by_pair = {(r.match, r.query): r for r in result.loops}
    assert by_pair[1, 6].verdict == "no loop" and by_pair[1, 6].reason == "Gamma 1.000 <= 2.95"
    assert by_pair[0, 7].verdict == by_pair[0, 6].verdict == "accepted"
    assert [r.query_ping for r in result.loops] == [60, 60, 70]
    # verification searched from the estimate, as far as the gate allowed past the crops' reach
    asked = {(r.match, r.query): r for r in verifier.requests}
    gate = by_pair[0, 7].gate_m
    assert asked[0, 7].seed is None and np.isclose(asked[0, 7].max_shift_m,
                                                   gate - np.sqrt(2) * HALF)
    # the loops pull the drifted end back: the last keyframe ends near its true place
    dr_error = np.linalg.norm(dr[7, :2, 3] - truth[7, :2, 3])
    error = np.linalg.norm(result.graph.poses[7, :2, 3] - truth[7, :2, 3])
    assert dr_error > 5.0 and error < 0.1 * dr_error
    assert len(result.loop_factors) == 2 and result.graph.kept.all()

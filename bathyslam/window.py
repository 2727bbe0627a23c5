"""What one window of the SLAM core computes: the candidate pairs its search found, what
was measured of each (Gamma, the place match, the registration), and the verdict that turns
a measurement into a `LoopRecord`; with the interfaces the core asks of a detector and a
verifier (`Detector`, `Verifier`), which the PCSS detector, the benchmark's fixed
proposals and the tests' stubs implement."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Protocol, Sequence

import numpy as np

from bathyslam.candidates import Candidate
from bathyslam.compute import Executor
from bathyslam.loops import LoopRecord, Verdict
from bathyslam.pcss.features import FeatureMaps
from bathyslam.pcss.place import PlaceMatch
from bathyslam.pcss.similarity import Similarity
from bathyslam.registration import Request, Verification
from bathyslam.submaps import Keyframe

Progress = Callable[[int, int], None]
SigmaOf = Callable[[np.ndarray], np.ndarray]  # keyframe ids -> sigma (m) relative to a query


@dataclass(frozen=True)
class Measured:
    """A candidate and what the window measured of it: its similarity, the place search's
    match if it proposed the pair, the registration if one ran."""

    candidate: Candidate
    similarity: Similarity
    verification: Verification | None = None
    place: PlaceMatch | None = None


@dataclass(frozen=True)
class Judge:
    """What a verdict needs besides the measurement: the detector's threshold, whether
    verification is on, and where the keyframes are (the pings, the plan positions in the
    estimate the search used and in DR)."""

    threshold: float
    verifying: bool
    pings: np.ndarray  # (K,)
    xy: np.ndarray  # (>= K, 2) in the estimate
    dr_xy: np.ndarray  # (>= K, 2) in dead reckoning

    def __call__(self, m: Measured) -> LoopRecord:
        """The measurement's verdict and why, as its loop record."""
        c, v = m.candidate, m.verification
        verdict: Verdict
        if m.similarity.gamma <= self.threshold and m.place is None:
            verdict, reason = "no loop", f"Gamma {m.similarity.gamma:.3f} <= {self.threshold}"
        elif v is None:
            verdict, reason = "not verified", (
                f"over verification.max_per_query for keyframe {c.query}" if self.verifying
                else "verification off")
        else:
            verdict, reason = ("accepted" if v.accepted else "rejected"), v.reason
        i, q = c.match, c.query
        return LoopRecord(
            query=q, match=i, query_ping=int(self.pings[q]), match_ping=int(self.pings[i]),
            similarity=m.similarity, distance_m=float(np.linalg.norm(self.xy[i] - self.xy[q])),
            dr_distance_m=float(np.linalg.norm(self.dr_xy[i] - self.dr_xy[q])),
            gate_m=c.gate_m, verdict=verdict, reason=reason, verification=v,
            place_score=None if m.place is None else m.place.score, past_gate=c.past_gate)


class Detector(Protocol):
    """What the SLAM core asks of a loop detector: per query keyframe, the earlier ones its
    gate admits (and, for the place search, those just past it), and their similarity;
    a pair is a loop when its Gamma passes `threshold`."""

    half_size_m: float  # the crops' half size
    threshold: float

    def add_keyframes(self, keyframes: Sequence[Keyframe], pool: Executor | None = None,
                      progress: Progress | None = None) -> list[FeatureMaps]: ...

    def candidates(self, q: int, xy: np.ndarray, sigma_m: SigmaOf
                   ) -> tuple[np.ndarray, np.ndarray]: ...

    def beyond(self, q: int, xy: np.ndarray, sigma_m: SigmaOf, *, sigmas: float, limit: int
               ) -> tuple[np.ndarray, np.ndarray]: ...

    def score(self, pairs: np.ndarray, pool: Executor | None = None,
              transform: np.ndarray | None = None) -> list[Similarity]: ...


class Verifier(Protocol):
    """What the SLAM core asks of loop verification: which of a window's loops to register,
    and the registrations."""

    def select(self, candidates: Sequence[Candidate], xy: np.ndarray) -> list[int]: ...

    def verify(self, requests: Sequence[Request], *, poses: np.ndarray, pool: Executor
               ) -> list[Verification]: ...

"""The loop record: one per scored keyframe pair, from the detector's score to the graph's
verdict. loops.csv, the run summaries, the recording's edges and the evaluator all read it."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from bathyslam.pcss.similarity import Similarity
from bathyslam.registration import Verification

Verdict = Literal["no loop", "not verified", "rejected", "accepted", "dropped"]
VERDICTS: tuple[Verdict, ...] = ("no loop", "not verified", "rejected", "accepted", "dropped")


@dataclass(frozen=True)
class LoopRecord:
    """A scored pair (query later than match) and what became of it.

    verdict: "no loop" (Gamma at or below the threshold and not a place proposal), "not
    verified" (verification off, or over `max_per_query`), "rejected" (by verification),
    "accepted" (a loop factor the graph kept), "dropped" (accepted by verification,
    disowned by the graph); `reason` says why in words. `distance_m` is the keyframes'
    horizontal distance in the estimate the search used, `gate_m` the distance the gate
    allowed there (for a proposal `past_gate`, the place search's wider gate: the
    detector's did not allow it)."""

    query: int
    match: int
    query_ping: int
    match_ping: int
    similarity: Similarity
    distance_m: float
    dr_distance_m: float
    gate_m: float
    verdict: Verdict
    reason: str
    verification: Verification | None = None
    weight: float | None = None  # robust weight at the solution, for loop factors
    place_score: float | None = None  # proposed by the place search (pcss.place_search)
    past_gate: bool = False  # ... among keyframes past the detector's gate (`gate_m`: the
    #   place search's wider one)

    @property
    def is_loop(self) -> bool:
        """Gamma passed the threshold (whatever verification said)."""
        return self.verdict != "no loop"

    @property
    def is_factor(self) -> bool:
        """It entered the graph as a loop factor."""
        return self.verdict in ("accepted", "dropped")


def pair_ids(records: list[LoopRecord]) -> np.ndarray:
    """(n, 2) keyframe ids [match, query] of the records."""
    return np.array([[r.match, r.query] for r in records], dtype=np.int64).reshape(-1, 2)


def counts(records: list[LoopRecord]) -> dict[str, int]:
    """How many records have each verdict."""
    return {v: sum(r.verdict == v for r in records) for v in VERDICTS}


def rejection_reasons(records: list[LoopRecord]) -> dict[str, int]:
    """Verification's rejections by the first two words of their reason."""
    out: dict[str, int] = {}
    for r in records:
        if r.verdict == "rejected":
            key = " ".join(r.reason.split(" ")[:2])
            out[key] = out.get(key, 0) + 1
    return out

"""A candidate loop: the pair of keyframes a window's search proposes, with the gate that let
it in. The detector, the place search, the verifier and the journal all take these."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np


@dataclass(frozen=True)
class Candidate:
    """A pair the window scores: earlier keyframe `match`, later `query`, the distance
    `gate_m` the search allowed between them; `past_gate` if only the place search's wider
    gate let it in."""

    query: int
    match: int
    gate_m: float
    past_gate: bool = False

    @property
    def pair(self) -> tuple[int, int]:
        """(match, query), the order the detector and the verifier take pairs in."""
        return self.match, self.query


def pairs_of(candidates: Sequence[Candidate]) -> np.ndarray:
    """(n, 2) keyframe ids [match, query]."""
    return np.array([c.pair for c in candidates], dtype=np.int64).reshape(-1, 2)

"""The SLAM core's window journal: what each window's scoring and verification measured,
saved as the window finishes, so `run --resume` replays finished windows instead of
computing them again. The graph is rebuilt from the replayed measurements (iSAM2 is
deterministic), so a resumed run ends bit for bit where an uninterrupted one does."""

from __future__ import annotations

import logging
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from bathyslam.outputs import atomic_path
from bathyslam.pcss.place import PlaceMatch
from bathyslam.pcss.similarity import Similarity
from bathyslam.registration import Verification

log = logging.getLogger(__name__)

_FLOATS = ("overlap", "fitness", "rmse_m", "correction_m", "seconds")
_PLACE_FLOATS = ("score", "ncc", "yaw", "overlap")


@dataclass(frozen=True)
class WindowOutcome:
    """One window's measurements: its scored pairs [match, query], their similarities and,
    by index into the pairs, the verifications that ran."""

    pairs: np.ndarray  # (n, 2)
    similarities: list[Similarity]
    verified: dict[int, Verification]
    place: dict[int, PlaceMatch] = field(default_factory=dict)  # the place search's proposals


class WindowJournal:
    """One .npz per finished window under `folder` (no pickle: arrays and strings only)."""

    def __init__(self, folder: Path) -> None:
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)

    def _path(self, window: int) -> Path:
        return self.folder / f"window-{window:06d}.npz"

    def save(self, window: int, outcome: WindowOutcome) -> None:
        ids = sorted(outcome.verified)
        vs = [outcome.verified[k] for k in ids]
        arrays = {"pairs": outcome.pairs,
                  "gamma": np.array([s.gamma for s in outcome.similarities], dtype=np.float64),
                  "S": np.array([s.S for s in outcome.similarities], dtype=np.float64).reshape(-1, 6),
                  "index": np.array(ids, dtype=np.int64),
                  "accepted": np.array([v.accepted for v in vs], dtype=bool),
                  "reason": np.array([v.reason for v in vs], dtype=str),
                  "T": np.array([v.T for v in vs], dtype=np.float64).reshape(-1, 4, 4),
                  "covariance": np.array([v.covariance for v in vs], dtype=np.float64).reshape(-1, 6, 6),
                  "degenerate": np.array([v.degenerate for v in vs], dtype=np.int64),
                  **{f: np.array([getattr(v, f) for v in vs], dtype=np.float64) for f in _FLOATS}}
        places = sorted(outcome.place)
        ms = [outcome.place[k] for k in places]
        arrays |= {"place_index": np.array(places, dtype=np.int64),
                   "place_shift_m": np.array([m.shift_m for m in ms], dtype=np.float64).reshape(-1, 2),
                   **{f"place_{f}": np.array([getattr(m, f) for m in ms], dtype=np.float64)
                      for f in _PLACE_FLOATS}}
        with atomic_path(self._path(window)) as tmp:
            np.savez(tmp, **arrays)

    def load(self, window: int, pairs: np.ndarray) -> WindowOutcome | None:
        """The window's saved outcome if it is there, whole, and for these pairs (then
        perhaps more: the place search's proposals past the gate, appended)."""
        path = self._path(window)
        if not path.is_file():
            return None
        try:
            with np.load(path, allow_pickle=False) as z:
                a = {k: z[k] for k in z.files}
            sims = [Similarity(gamma=float(g), S=s) for g, s in zip(a["gamma"], a["S"])]
            verified = {int(k): Verification(
                accepted=bool(a["accepted"][n]), reason=str(a["reason"][n]), T=a["T"][n],
                covariance=a["covariance"][n], degenerate=int(a["degenerate"][n]),
                **{f: float(a[f][n]) for f in _FLOATS}) for n, k in enumerate(a["index"])}
            place = {int(k): PlaceMatch(shift_m=a["place_shift_m"][n],
                                        **{f: float(a[f"place_{f}"][n]) for f in _PLACE_FLOATS})
                     for n, k in enumerate(a["place_index"])}
            saved = a["pairs"].reshape(-1, 2)
            same = np.array_equal(saved[:len(pairs)], pairs) and len(sims) == len(saved)
        except (OSError, ValueError, EOFError, KeyError, IndexError, zipfile.BadZipFile):
            same = False
        if not same:
            log.warning("%s: damaged or from other pairs; computing the window again", path)
            return None
        return WindowOutcome(pairs=saved, similarities=sims, verified=verified, place=place)

"""The SLAM core's window journal: what each window's scoring and verification measured,
saved as the window finishes, so `run --resume` replays finished windows instead of
computing them again. The graph is rebuilt from the replayed measurements (iSAM2 is
deterministic), so a resumed run ends bit for bit where an uninterrupted one does."""

from __future__ import annotations

import logging
import zipfile
from pathlib import Path
from typing import Sequence

import numpy as np

from bathyslam.outputs import atomic_path
from bathyslam.pcss.place import PlaceMatch
from bathyslam.pcss.similarity import Similarity
from bathyslam.registration import Verification
from bathyslam.candidates import Candidate, pairs_of
from bathyslam.window import Measured

log = logging.getLogger(__name__)

_FLOATS = ("overlap", "fitness", "rmse_m", "correction_m", "seconds")
_PLACE_FLOATS = ("score", "ncc", "yaw", "overlap")


class WindowJournal:
    """One .npz per finished window under `folder` (no pickle: arrays and strings only)."""

    def __init__(self, folder: Path) -> None:
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)

    def _path(self, window: int) -> Path:
        return self.folder / f"window-{window:06d}.npz"

    def save(self, window: int, measured: Sequence[Measured]) -> None:
        """The window's measurements: their pairs [match, query], similarities, and by index
        into the pairs the registrations that ran and the place matches."""
        ids = [k for k, m in enumerate(measured) if m.verification is not None]
        vs = [measured[k].verification for k in ids]
        sims = [m.similarity for m in measured]
        arrays = {"pairs": pairs_of([m.candidate for m in measured]),
                  "gamma": np.array([s.gamma for s in sims], dtype=np.float64),
                  "S": np.array([s.S for s in sims], dtype=np.float64).reshape(-1, 6),
                  "index": np.array(ids, dtype=np.int64),
                  "accepted": np.array([v.accepted for v in vs], dtype=bool),
                  "reason": np.array([v.reason for v in vs], dtype=str),
                  "T": np.array([v.T for v in vs], dtype=np.float64).reshape(-1, 4, 4),
                  "covariance": np.array([v.covariance for v in vs],
                                         dtype=np.float64).reshape(-1, 6, 6),
                  "degenerate": np.array([v.degenerate for v in vs], dtype=np.int64),
                  **{f: np.array([getattr(v, f) for v in vs], dtype=np.float64) for f in _FLOATS}}
        places = [k for k, m in enumerate(measured) if m.place is not None]
        ms = [measured[k].place for k in places]
        arrays |= {"place_index": np.array(places, dtype=np.int64),
                   "place_shift_m": np.array([m.shift_m for m in ms],
                                             dtype=np.float64).reshape(-1, 2),
                   **{f"place_{f}": np.array([getattr(m, f) for m in ms], dtype=np.float64)
                      for f in _PLACE_FLOATS}}
        with atomic_path(self._path(window)) as tmp:
            np.savez(tmp, **arrays)

    def load(self, window: int, found: Sequence[Candidate], far: Sequence[Candidate] = ()
             ) -> list[Measured] | None:
        """The window's saved measurements if they are there, whole, and for the candidates
        `found` (then perhaps more: the place search's proposals among `far`, past the gate,
        appended)."""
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
            beyond = {c.pair: c for c in far}
            extra = [beyond.get((int(i), int(q))) for i, q in saved[len(found):]]
            same = (np.array_equal(saved[:len(found)], pairs_of(found)) and len(sims) == len(saved)
                    and None not in extra)
        except (OSError, ValueError, EOFError, KeyError, IndexError, zipfile.BadZipFile):
            same = False
        if not same:
            log.warning("%s: damaged or from other candidates; computing the window again", path)
            return None
        return [Measured(candidate=c, similarity=s, verification=verified.get(k),
                         place=place.get(k))
                for k, (c, s) in enumerate(zip([*found, *extra], sims))]

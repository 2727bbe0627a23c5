"""Seeded mutations of every real vendor file, read by bathyslam's readers: how many end in a
one-line error, a traceback, a hang or an accepted survey, and whether an accepted one is
plausible (tests/test_io_vendor.py `plausible`: depths a seabed has, no day-long silence, no
platform past 50 m/s). The CI test runs 25 per file; this is the nightly size.

    .venv/bin/python benchmarks/fuzz_readers.py [--mutations 1000] [--seed 0]

Mutations: 1-32 random bytes flipped; 76 bytes overwritten at a random place; a cut at a
random place; a random stretch repeated. Writes benchmarks/results/fuzz.md.
"""

from __future__ import annotations

import argparse
import signal
import sys
import tempfile
from collections import Counter
from pathlib import Path

import numpy as np
from results_table import save_table

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from real_files import FILES, REAL  # noqa: E402
from test_io_vendor import plausible  # noqa: E402

from bathyslam.errors import SurveyFormatError  # noqa: E402
from bathyslam.io import open_path  # noqa: E402

HANG_S = 30


def mutate(raw: bytes, rng: np.random.Generator) -> bytes:
    out = bytearray(raw)
    kind = rng.integers(4)
    if kind == 0:
        for at in rng.integers(0, len(out), rng.integers(1, 33)):
            out[at] = int(rng.integers(256))
    elif kind == 1:
        at = int(rng.integers(0, len(out) - 76))
        out[at:at + 76] = rng.integers(0, 256, 76, dtype=np.uint8).tobytes()
    elif kind == 2:
        out = out[:int(rng.integers(0, len(out)))]
    else:
        a = int(rng.integers(0, len(out)))
        b = min(len(out), a + int(rng.integers(1, 4096)))
        out = out[:b] + out[a:b] + out[b:]
    return bytes(out)


def outcome(path: Path, original) -> str:
    def hang(*_):
        raise TimeoutError

    signal.signal(signal.SIGALRM, hang)
    signal.alarm(HANG_S)
    try:
        survey = open_path(path)
    except SurveyFormatError as err:
        return "one-line error" if "\n" not in str(err) else "traceback"
    except TimeoutError:
        return "hang"
    except Exception:  # noqa: BLE001 - what the fuzz is for
        return "traceback"
    finally:
        signal.alarm(0)
    same = (survey.n_pings == original.n_pings and survey.n_soundings == original.n_soundings
            and np.array_equal(survey.soundings, original.soundings))
    if same:
        return "accepted, unchanged"
    return "accepted, plausible" if plausible(survey) else "accepted, absurd"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--mutations", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    kinds = ["one-line error", "traceback", "hang", "accepted, unchanged",
             "accepted, plausible", "accepted, absurd"]
    rows = [f"{args.mutations} mutations per file, seed {args.seed}.", "",
            "| file | " + " | ".join(kinds) + " |", "| --- |" + " ---: |" * len(kinds)]
    with tempfile.TemporaryDirectory() as tmp:
        for k, name in enumerate(sorted(FILES)):
            rng = np.random.default_rng([args.seed, k])
            raw = (REAL / name).read_bytes()
            original = open_path(REAL / name)
            counts: Counter = Counter()
            for _ in range(args.mutations):
                path = Path(tmp) / name
                path.write_bytes(mutate(raw, rng))
                counts[outcome(path, original)] += 1
            rows.append(f"| {name} | " + " | ".join(str(counts[c]) for c in kinds) + " |")
            print(rows[-1], flush=True)
    save_table("fuzz", "Mutated vendor files through the readers", rows)


if __name__ == "__main__":
    main()

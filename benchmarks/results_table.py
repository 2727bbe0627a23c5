"""Shared by the benchmark scripts: time a call, write a markdown table to benchmarks/results/."""

from __future__ import annotations

import statistics
import sys
import time
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"


def save_table(name: str, title: str, rows: list[str]) -> str:
    """Write `results/<name>.md` with the title, the command that made it and the rows."""
    script = Path(sys.argv[0]).name
    text = "\n".join(rows) + "\n"
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / f"{name}.md").write_text(
        f"# {title}\n\n`.venv/bin/python benchmarks/{script}`\n\n{text}")
    print(text)
    return text


def median_time(fn, repeat: int) -> float:
    """Median wall time of `repeat` calls of `fn()` (s)."""
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)

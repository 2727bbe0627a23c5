"""Shared by the benchmark scripts: write a markdown table to benchmarks/results/."""

from __future__ import annotations

import sys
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

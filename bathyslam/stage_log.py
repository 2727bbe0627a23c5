"""The run's stage log: each stage timed, its statistics kept (`stats`), and whoever watches
the run told as stages start and end (`Event`); report.json's `stages` is built here."""

from __future__ import annotations

import time
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, Callable, Iterator, Literal

from bathyslam.stats import Stats


@dataclass(frozen=True)
class Event:
    """What a run tells whoever watches it: a stage (or a step's progress) `running`, a stage
    `done` after `seconds`, or a line `said` (e.g. the scales chosen)."""

    text: str
    kind: Literal["running", "done", "said"]
    seconds: float | None = None


Notify = Callable[[Event], None]


@dataclass(frozen=True)
class StageEntry:
    """A stage as report.json's `stages` has it: running or done, its seconds, its stats."""

    status: Literal["running", "done"]
    seconds: float = 0.0
    stats: Stats | None = None

    def as_json(self) -> dict[str, Any]:
        return {"status": self.status, "seconds": self.seconds,
                **(self.stats.entry() if self.stats is not None else {})}


class Timed:
    """A stage's slot while it runs: the body sets `stats`."""

    stats: Stats | None = None


class StageLog:
    """Times each stage, keeps its statistics and tells `notify` as stages start and end."""

    def __init__(self, notify: Notify | None = None) -> None:
        self.stages: dict[str, StageEntry] = {}
        self.notify = notify or (lambda event: None)
        self.current: str | None = None  # the stage running now, for an interruption's message

    def finished(self) -> list[str]:
        return [name for name, e in self.stages.items() if e.status == "done"]

    def stats(self, name: str) -> Stats | None:
        """A finished stage's statistics (None: not run)."""
        entry = self.stages.get(name)
        return None if entry is None else entry.stats

    def running(self, name: str) -> None:
        """Stage (or step) `name` starts."""
        self.current = name
        self.notify(Event(name, "running"))

    def start(self, name: str) -> None:
        """Stage `name` starts, its place in the report kept from here (`record` ends it)."""
        self.stages.setdefault(name, StageEntry(status="running"))
        self.running(name)

    @contextmanager
    def stage(self, name: str) -> Iterator[Timed]:
        slot = Timed()
        self.start(name)
        start = time.perf_counter()
        yield slot
        self.record(name, time.perf_counter() - start, slot.stats)

    def say(self, line: str) -> None:
        """A line for whoever watches the run (the CLI prints it), e.g. the scales chosen."""
        self.notify(Event(line, "said"))

    def record(self, name: str, seconds: float, stats: Stats | None = None) -> None:
        """Stage `name` done in `seconds` (timed here, or elsewhere: the SLAM core interleaves
        detection, verification and graph)."""
        self.stages[name] = StageEntry(status="done", seconds=round(seconds, 3), stats=stats)
        self.notify(Event(name, "done", round(seconds, 3)))

    def as_json(self) -> dict[str, dict[str, Any]]:
        """report.json's `stages`: built here, from the stages' statistics, and nowhere else."""
        return {name: e.as_json() for name, e in self.stages.items()}

    def progress(self, stage: str, what: str) -> Callable[[int, int], None]:
        """A (done, total) callback that tells `notify` the count, elapsed time and ETA."""
        start = time.perf_counter()

        def report(k: int, n: int) -> None:
            elapsed = time.perf_counter() - start
            eta = f", ETA {elapsed / k * (n - k):.0f} s" if k else ""
            self.notify(Event(f"{stage}: {what} {k:,}/{n:,} ({elapsed:.0f} s{eta})", "running"))
        return report

"""Exceptions bathyslam raises for bad input; the CLI prints them as one line and exits 2."""

from __future__ import annotations


class BathyslamError(Exception):
    """Base class: a problem with the user's input, reported without a traceback."""


class ConfigError(BathyslamError):
    """A config file that is missing, unparsable or invalid (names file and key)."""


class SurveyFormatError(BathyslamError):
    """A survey file that is missing, truncated or corrupt (names file, ping, byte offset)."""


class Interrupted(Exception):
    """The run was interrupted (SIGINT); says what was finished and how to resume it."""

    def __init__(self, *, stage: str | None, finished: list[str]) -> None:
        self.stage, self.finished = stage, finished
        done = ", ".join(finished) if finished else "nothing"
        super().__init__(f"interrupted{f' during {stage}' if stage else ''} (finished: {done})")

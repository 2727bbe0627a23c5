"""The orchestrator: survey -> DR -> keyframes -> loops -> graph -> map -> outputs.

`run` is a list of named steps; each is timed into `report.json`. Stages this version does
not provide yet are listed as such in the report and on the terminal.
"""

from __future__ import annotations

import time
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Callable, Iterator

from bathyslam.config import BathySlamConfig, dump_config
from bathyslam.evaluation.drift import drift_metrics
from bathyslam.io import open_survey
from bathyslam.navigation import dead_reckon
from bathyslam.outputs import write_json, write_text
from bathyslam.summary import survey_summary
from bathyslam.trajectory_io import write_tum

PLANNED_STAGES = ("survey", "navigation", "submaps", "detection", "verification", "graph",
                  "mapping", "visualisation")


class StageLog:
    """Times each stage, records what it produced and tells `notify` as stages start/end."""

    def __init__(self, notify: Callable[[str, dict | None], None] | None = None) -> None:
        self.stages: dict[str, dict[str, Any]] = {}
        self.notify = notify or (lambda name, entry: None)

    @contextmanager
    def stage(self, name: str) -> Iterator[dict[str, Any]]:
        entry: dict[str, Any] = {"status": "running"}
        self.stages[name] = entry
        self.notify(name, None)
        start = time.perf_counter()
        yield entry
        entry["seconds"] = round(time.perf_counter() - start, 3)
        entry["status"] = "done"
        self.notify(name, entry)

    def unavailable(self) -> list[str]:
        return [s for s in PLANNED_STAGES if s not in self.stages]


def run(config: BathySlamConfig, run_dir: Path, visualise: bool = True,
        notify: Callable[[str, dict | None], None] | None = None) -> dict[str, Any]:
    """Run every available stage on the configured survey, writing into `run_dir`.

    `notify(stage, entry)` is called when a stage starts (entry None) and ends.
    """
    run_dir.mkdir(parents=True, exist_ok=True)
    write_text(run_dir / "config.yaml", dump_config(config))
    log = StageLog(notify)

    # survey: read or simulate
    with log.stage("survey") as entry:
        survey = open_survey(config)
        summary = survey_summary(survey)
        entry.update(pings=survey.n_pings, soundings=survey.n_soundings)
        if survey.true_poses is not None:
            write_tum(run_dir / "trajectory_truth.tum", survey.ping_time_s, survey.true_poses)

    # navigation: dead-reckoned pose and covariance per ping
    with log.stage("navigation") as entry:
        dr = dead_reckon(survey, config.navigation)
        write_tum(run_dir / "trajectory_dr.tum", survey.ping_time_s, dr.poses)
        entry.update(mode=dr.mode, distance_m=round(float(dr.distance_m[-1]), 2))
        if survey.true_poses is not None:
            entry.update(drift_metrics(dr.poses, survey.true_poses, dr.distance_m))

    report = {
        "config": config.name,
        "run_dir": str(run_dir),
        "survey": summary,
        "stages": log.stages,
        "not_yet_available": log.unavailable(),
        "visualisation_requested": visualise,
    }
    write_json(run_dir / "report.json", report)
    return report

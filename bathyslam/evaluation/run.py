"""`evaluate RUN_DIR`: recompute a finished run's metrics from its files.

Trajectories come from the TUM files, loops from loops.csv; the consistency error needs
the soundings, so the survey is opened again from the run's own config.yaml and
georeferenced with the DR and the optimised poses.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from bathyslam.config import load_config
from bathyslam.errors import BathyslamError
from bathyslam.evaluation.trajectory import trajectory_metrics
from bathyslam.geometry import travelled
from bathyslam.dataset import open_survey
from bathyslam.mapping import consistency, survey_lines
from bathyslam.outputs import write_json
from bathyslam.run_folder import FolderLock, require_complete
from bathyslam.trajectory_io import read_tum


def _require(path: Path) -> Path:
    if not path.is_file():
        raise BathyslamError(f"{path}: missing (is {path.parent} a finished `run` folder?)")
    return path


def loop_metrics(loops_csv: Path, half_size_m: float) -> dict:
    """Counts of proposed / verified / accepted loops and, with labels, their precision."""
    try:
        with open(loops_csv, newline="") as fh:
            reader = csv.DictReader(fh)
            missing = {"decision", "label", "true_pose_error_m"} - set(reader.fieldnames or ())
            if missing:
                raise BathyslamError(f"{loops_csv}: not a bathyslam loops.csv (no "
                                     f"{', '.join(sorted(missing))} column)")
            rows = list(reader)
    except (UnicodeDecodeError, csv.Error) as err:
        raise BathyslamError(f"{loops_csv}: not a readable CSV file ({err})"[:300]) from None
    for n, r in enumerate(rows, start=2):
        if None in r or any(v is None for v in r.values()):
            raise BathyslamError(f"{loops_csv}: line {n}: the row is not as wide as the header")
        try:
            float(r["true_pose_error_m"] or 0.0)
        except ValueError:
            raise BathyslamError(f"{loops_csv}: line {n}: true_pose_error_m is not a "
                                 "number") from None
    accepted = [r for r in rows if r.get("decision") == "accepted"]
    out = {"pairs_scored": len(rows),
           "proposed": sum(r["decision"] != "no loop" for r in rows),
           "verified": sum(r["decision"] in ("accepted", "rejected", "dropped") for r in rows),
           "accepted": len(accepted)}
    labelled = [r for r in accepted if r["label"] in ("positive", "negative")]
    if labelled:
        out["accepted_precision"] = float(np.mean([r["label"] == "positive" for r in labelled]))
    errors = [float(r["true_pose_error_m"]) for r in accepted if r["true_pose_error_m"]]
    if errors:
        out["accepted_pose_error_max_m"] = max(errors)
        out["accepted_error_over_0p1d"] = int(sum(e > 0.1 * half_size_m for e in errors))
    return out


def evaluate_run(run_dir: Path) -> dict:
    """Metrics of a run: ATE/RPE (with truth), consistency before/after, loops; writes
    evaluation.json into the run folder."""
    run_dir = Path(run_dir)
    require_complete(run_dir)
    with FolderLock(run_dir):  # no run swaps the folder away meanwhile
        out = _metrics(run_dir)
        write_json(run_dir / "evaluation.json", out)
    return out


def _metrics(run_dir: Path) -> dict:
    config = load_config(_require(run_dir / "config.yaml"))
    d = config.submaps.crop_half_size_m
    _, dr = read_tum(_require(run_dir / "trajectory_dr.tum"))
    _, opt = read_tum(_require(run_dir / "trajectory_optimized.tum"))
    survey = open_survey(config).survey
    if not len(dr) == len(opt) == survey.n_pings:
        raise BathyslamError(f"{run_dir}: trajectories have {len(dr)} / {len(opt)} poses but the "
                             f"survey has {survey.n_pings} pings")
    distance = travelled(dr[:, :3, 3])
    out: dict = {"loops": loop_metrics(_require(run_dir / "loops.csv"), d)}
    truth_file = run_dir / "trajectory_truth.tum"
    if truth_file.is_file():
        _, truth = read_tum(truth_file)
        delta = 10 * config.submaps.keyframe_spacing_m
        out["dr"] = trajectory_metrics(dr, truth, distance, delta)
        out["optimised"] = trajectory_metrics(opt, truth, distance, delta)
    cell = config.mapping.cell_frac * d
    lines = survey_lines(dr, distance, config.mapping, d)
    out["consistency_before"] = consistency(survey.world_soundings(dr), lines,
                                            survey.ping_offsets, cell).metrics()
    out["consistency_after"] = consistency(survey.world_soundings(opt), lines,
                                           survey.ping_offsets, cell).metrics()
    return out

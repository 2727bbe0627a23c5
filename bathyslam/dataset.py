"""The survey a config describes, and apart from it its ground truth: simulated (`sim`), or
read with the configured reader (`io`, many line files merged into one survey) with the
fixes and truth files it names; and what identifies those files for `run --resume`."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import NamedTuple

import numpy as np

from bathyslam.config import BathySlamConfig
from bathyslam.errors import BathyslamError
from bathyslam.io import detect_format, localise, open_path, survey_paths
from bathyslam.io.native import read_truth
from bathyslam.survey import Survey
from bathyslam.truth import Truth


class Opened(NamedTuple):
    """A survey as opened, and apart from it its ground truth (None: not known)."""

    survey: Survey
    truth: Truth | None


def open_survey(config: BathySlamConfig) -> Opened:
    """The survey a config describes, simulated or read with the configured reader (many
    line files merged into one survey), and its truth: the simulator's, `dataset.truth`'s,
    or what a bathyslam survey file carries."""
    ds = config.dataset
    if ds.format == "synthetic":
        from bathyslam.sim.simulate import simulate

        sim = simulate(config.simulation, config.seed, name=config.name)
        survey = localise(sim.survey)
        truth = sim.truth.shifted(survey.meta["origin_m"])
        return Opened(attach_fixes(survey, ds.fixes) if ds.fixes is not None else survey, truth)
    if ds.path is None or ds.path == []:
        src = config._source or "the config"
        raise BathyslamError(f"{src}: dataset.path is not set (edit it or pass --set "
                             "dataset.path=...)")
    survey = open_path(ds.path, ds.format, crs=ds.crs, frame=ds.frame)
    if ds.fixes is not None:
        survey = attach_fixes(survey, ds.fixes)
    if ds.truth is not None:
        return Opened(survey, truth_by_time(survey, ds.truth))
    return Opened(survey, carried_truth(ds.path, ds.format, survey))


def carried_truth(path, fmt: str, survey: Survey) -> Truth | None:
    """The truth a single bathyslam survey file carries, in the survey's frame."""
    files = survey_paths(path)
    if len(files) != 1 or (detect_format(files[0]) if fmt == "auto" else fmt) != "bathyslam":
        return None
    carried = read_truth(files[0])
    if carried is None:
        return None
    times, truth = carried
    if len(times) != survey.n_pings:
        raise BathyslamError(f"{files[0]}: true_poses has {len(times)} poses for "
                             f"{survey.n_pings} pings")
    return truth.shifted(survey.meta.get("origin_m", (0.0, 0.0)))


def truth_by_time(survey: Survey, truth_path: Path) -> Truth:
    """The true poses of a bathyslam-format truth survey, matched to `survey`'s pings by
    time, in its frame."""
    carried = read_truth(truth_path)
    if carried is None:
        raise BathyslamError(f"{truth_path}: has no true poses")
    times, truth = carried
    true_poses = truth.shifted(survey.meta.get("origin_m", (0.0, 0.0))).poses
    after = np.clip(np.searchsorted(times, survey.ping_time_s), 1, len(times) - 1)
    nearer_before = (np.abs(times[after - 1] - survey.ping_time_s)
                     < np.abs(times[after] - survey.ping_time_s))
    k = np.where(nearer_before | (len(times) == 1), after - 1, after)  # the nearest time
    matched = np.abs(times[k] - survey.ping_time_s) < 5e-4
    if not matched.all():
        raise BathyslamError(f"{truth_path}: no true pose for ping time "
                             f"{survey.ping_time_s[np.argmax(~matched)]:.3f} s")
    return Truth(poses=true_poses[k])


def input_fingerprint(config: BathySlamConfig) -> dict[str, list]:
    """What identifies the files a config reads (survey, fixes, truth): per file its size,
    modification time and a SHA-1 of its first and last MiB (fast on a 10 GB file); a folder
    by its files' names, sizes and times. `run --resume` refuses when it changed."""
    ds = config.dataset
    if ds.format == "synthetic" and ds.fixes is None:
        return {}
    paths = [] if ds.format == "synthetic" else survey_paths(ds.path)
    paths += [Path(p) for p in (ds.fixes, ds.truth) if p is not None]
    out: dict[str, list] = {}
    for root in paths:
        files = sorted(p for p in Path(root).rglob("*") if p.is_file()) if Path(root).is_dir() \
            else [Path(root)]
        for f in files:
            st = f.stat()
            out[str(f.resolve())] = [st.st_size, st.st_mtime_ns, _ends_sha1(f, st.st_size)]
    return out


def _ends_sha1(path: Path, size: int, block: int = 1 << 20) -> str:
    import hashlib

    h = hashlib.sha1()
    with open(path, "rb") as fh:
        h.update(fh.read(block))
        if size > block:
            fh.seek(max(block, size - block))
            h.update(fh.read(block))
    return h.hexdigest()


def attach_fixes(survey: Survey, path: Path) -> Survey:
    """The survey with the fixes of a CSV file (`io.fixes`) instead of its own; how many fell
    outside its pings' time span in meta["fixes_dropped"]."""
    from bathyslam.io.fixes import read_fixes

    fixes, dropped = read_fixes(path, survey)
    return replace(survey, fixes=fixes, meta={**survey.meta, "fixes_file": str(path),
                                              "fixes_dropped": dropped})

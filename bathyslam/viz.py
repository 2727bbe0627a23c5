"""The rerun recording of a run (the only module importing rerun).

`recording.rrd` holds the map before and after optimisation (depth-coloured, down-sampled to
stay small), the DR, optimised and true trajectories, loop edges coloured by verdict, and
per-loop Gamma and ICP fitness on a `keyframe` timeline. Open it with `rerun recording.rrd`.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np

from bathyslam.loops import LoopRecord
from bathyslam.outputs import atomic_path

VERDICT_COLOURS = {"accepted": (40, 200, 60), "dropped": (240, 150, 30),
                   "rejected": (220, 40, 40), "not verified": (150, 150, 150)}


def _depth_colours(z: np.ndarray, lo: float, hi: float) -> np.ndarray:
    from matplotlib import colormaps

    u = np.clip((z - lo) / max(hi - lo, 1e-9), 0.0, 1.0)
    return (colormaps["viridis"](u)[:, :3] * 255).astype(np.uint8)


def _sample(points: np.ndarray, n: int, seed: int) -> np.ndarray:
    if len(points) <= n:
        return points
    idx = np.sort(np.random.default_rng(seed).choice(len(points), n, replace=False))
    return points[idx]


def write_recording(path: Path, before: np.ndarray, after: np.ndarray,
                    trajectories: dict[str, np.ndarray], kf_positions: np.ndarray, *,
                    loops: list[LoopRecord], max_points: int, seed: int) -> Path:
    """Log everything into an .rrd file, written atomically; `loops` are the records
    whose Gamma passed the threshold.

    The recording goes to rerun's in-memory sink and we write its bytes ourselves: rerun's file
    sink never returns from `flush` on a full disk, and its writer thread then blocks the exit."""
    import rerun as rr

    rec = rr.RecordingStream("bathyslam", recording_id=f"bathyslam-{seed}")
    memory = rec.memory_recording()
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    lo, hi = np.percentile(before[:, 2], [1, 99])
    for name, cloud in (("before", before), ("after", after)):
        pts = _sample(cloud, max_points, seed)
        rec.log(f"world/map/{name}", rr.Points3D(pts, colors=_depth_colours(pts[:, 2], lo, hi),
                                                 radii=0.05), static=True)
    colours = {"dr": (230, 120, 20), "optimised": (30, 120, 230), "truth": (240, 240, 240)}
    for name, traj in trajectories.items():
        rec.log(f"world/trajectory/{name}",
                rr.LineStrips3D([traj], colors=[colours.get(name, (200, 200, 200))], radii=0.5),
                static=True)
    for verdict, colour in VERDICT_COLOURS.items():
        segs = [[kf_positions[e.match], kf_positions[e.query]] for e in loops
                if e.verdict == verdict]
        if segs:
            rec.log(f"world/loops/{verdict}", rr.LineStrips3D(segs, colors=[colour], radii=0.3),
                    static=True)
    if loops:
        times = rr.TimeColumn("keyframe", sequence=[e.query for e in loops])
        rec.send_columns("plots/gamma", indexes=[times],
                         columns=rr.Scalars.columns(scalars=[e.similarity.gamma for e in loops]))
        reg = [e for e in loops if e.verification is not None and np.isfinite(e.verification.fitness)]
        if reg:
            rec.send_columns("plots/icp_fitness",
                             indexes=[rr.TimeColumn("keyframe", sequence=[e.query for e in reg])],
                             columns=rr.Scalars.columns(
                                 scalars=[e.verification.fitness for e in reg]))
    rec.flush()
    with atomic_path(path) as tmp:
        tmp.write_bytes(memory.drain_as_bytes())
    return path


def viewer_available() -> bool:
    """Whether `rerun` can open a window here (a display and the executable)."""
    has_display = bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    return has_display and shutil.which("rerun") is not None


def spawn_viewer(path: Path) -> None:
    """Open the recording in the rerun viewer, detached from this process."""
    import subprocess

    subprocess.Popen(["rerun", str(path)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                     start_new_session=True)

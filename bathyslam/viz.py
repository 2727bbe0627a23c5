"""The rerun recording of a run (the only module importing rerun): a view a surveyor reads
at a glance, and the SLAM replayed.

`recording.rrd` carries its own blueprint (three tabs):
- "before / after": the map with dead reckoning and the corrected map side by side (two 3D
  views opened on the same eye; rerun cannot link cameras, rerun-io/rerun#294), with the
  trajectories and the loop edges (accepted shown; rejected, dropped and unverified in the
  tree, hidden), above a top-down panel: depth before and after, consistency error before
  and after, and the after-minus-before depth, each with its colour bar in metres (depth
  positive down);
- "SLAM replay": on the `ping_time` timeline (the pings' own stamps), the estimate as each
  window of keyframes arrived: trajectory, accepted loops and map tiles moved by it, with
  Gamma and ICP fitness of each loop as it was scored; the viewer opens at the end;
- "loops": the loop table, and on the `loop` timeline (its row numbers) the two crops of
  each verified loop, the query's before and after registration.
Coordinates are metres relative to the first DR ping (`info/origin` says where that is), so
rerun's float32 keeps them to the millimetre. Size: each map is cut to `max_points` and the
replay's tiles to `max_points / 4` by seeded samples per tile (the pings nearest each
keyframe, an equal share each), the loop crops to `MAX_CROP_LOOPS` loops.
"""

from __future__ import annotations

import io
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np
from scipy.spatial.transform import Rotation

from bathyslam.clock import is_posix
from bathyslam.loops import LoopRecord
from bathyslam.mapping import MapGrids
from bathyslam.outputs import atomic_path

VERDICT_COLOURS = {"accepted": (40, 200, 60), "dropped": (240, 150, 30),
                   "rejected": (220, 40, 40), "not verified": (150, 150, 150)}
TRAJECTORY_COLOURS = {"dr": (230, 120, 20), "optimised": (30, 120, 230), "truth": (240, 240, 240)}
GRID_PANELS = ("depth_before", "depth_after", "consistency_before", "consistency_after",
               "depth_difference")
MAX_CROP_LOOPS = 48
_TILE_MOVE_M = 0.05  # a tile's pose is logged again only when it moved more
_MAX_STRIP = 1000  # vertices of a replayed trajectory (a survey's keyframes, thinned)
_CROP_POINTS = 1500  # per crop of the loop view
_POINT_RADIUS, _LINE_RADIUS, _LOOP_RADIUS = -1.5, -2.5, -1.5  # negative: UI points, any survey size


@dataclass(frozen=True)
class Scene:
    """What the recording shows; every array in the survey's local frame."""

    before: np.ndarray  # (N, 3) soundings with DR
    after: np.ndarray  # (N, 3) soundings corrected
    ping_offsets: np.ndarray  # (P + 1,)
    ping_time_s: np.ndarray  # (P,)
    trajectories: dict[str, np.ndarray]  # name -> (P, 3): dr, optimised, truth
    keyframe_pings: np.ndarray  # (K,)
    keyframe_dr: np.ndarray  # (K, 4, 4)
    keyframe_final: np.ndarray  # (K, 4, 4) after the graph's final solve
    keyframe_crops: list[np.ndarray]  # per keyframe, its sampled crop (DR world)
    estimates: tuple[tuple[int, np.ndarray], ...]  # per window (keyframes so far, their poses)
    loops: list[LoopRecord]  # the records whose Gamma passed the threshold
    grids: MapGrids
    crs: str | None
    survey_origin_m: tuple[float, float]


def _segments(xyz: np.ndarray, pairs: np.ndarray) -> np.ndarray:
    """(n, 2, 3) line segments between the keyframes of each pair (one array: rerun
    converts it at once, a list of segments one by one, 140 times slower)."""
    return np.stack([xyz[pairs[:, 0]], xyz[pairs[:, 1]]], axis=1)


def _slug(verdict: str) -> str:
    return verdict.replace(" ", "_")


def _depth_colours(depth: np.ndarray, lo: float, hi: float) -> np.ndarray:
    from matplotlib import colormaps

    u = np.clip((depth - lo) / max(hi - lo, 1e-9), 0.0, 1.0)
    return (colormaps["viridis_r"](u)[:, :3] * 255).astype(np.uint8)


def _sample(points: np.ndarray, n: int, seed: int) -> np.ndarray:
    if len(points) <= n:
        return points
    idx = np.sort(np.random.default_rng(seed).choice(len(points), n, replace=False))
    return points[idx]


def _time_kind(scene: Scene) -> str:
    """How the ping_time timeline holds the pings' own stamps: epoch seconds (after 1973) as
    timestamps, anything else (seconds since a start) as durations."""
    t = scene.ping_time_s
    return "timestamp" if is_posix(t) else "duration"


def _panel_png(image: np.ndarray, extent: list[float], *, title: str, label: str, cmap: str,
               vmin: float, vmax: float) -> bytes:
    """One top-down grid as a PNG with its colour bar."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    # axes placed in inches, shaped like the grid, not by a layout engine (constrained
    # layout took 40 % of each panel's time)
    w = 3.6
    h = float(np.clip(w * (extent[3] - extent[2]) / max(extent[1] - extent[0], 1e-9), 1.2, 6.0))
    left, right, bottom, top = 0.8, 1.1, 0.55, 0.35  # tick labels, colour bar, x label, title
    fig = plt.figure(figsize=(left + w + right, bottom + h + top))
    W, H = fig.get_size_inches()
    ax = fig.add_axes((left / W, bottom / H, w / W, h / H))
    im = ax.imshow(image.T, origin="lower", extent=extent, cmap=cmap, vmin=vmin, vmax=vmax)
    ax.set_title(title, fontsize=10)
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_aspect("equal", adjustable="datalim")  # a grid past the clip: its limits widen
    cax = fig.add_axes(((left + w + 0.15) / W, bottom / H, 0.15 / W, h / H))
    fig.colorbar(im, cax=cax, label=label)
    out = io.BytesIO()
    fig.savefig(out, format="png", dpi=100)
    plt.close(fig)
    return out.getvalue()


def _panels(grids: MapGrids, origin: np.ndarray) -> dict[str, bytes]:
    """The five top-down panels, depth positive down, coordinates relative to `origin`."""
    extent = [grids.extent[0] - origin[0], grids.extent[1] - origin[0],
              grids.extent[2] - origin[1], grids.extent[3] - origin[1]]
    before, after = -grids.depth_before, -grids.depth_after
    both = np.concatenate([before[np.isfinite(before)], after[np.isfinite(after)]])
    lo, hi = np.percentile(both, [1, 99]) if len(both) else (0.0, 1.0)
    spread = grids.spread_before[np.isfinite(grids.spread_before)]
    smax = float(np.percentile(spread, 98)) if len(spread) else 1.0
    diff = after - before
    finite = np.abs(diff[np.isfinite(diff)])
    dmax = max(float(np.percentile(finite, 98)), 1e-3) if len(finite) else 1.0
    common = {"extent": extent}
    return {
        "depth_before": _panel_png(before, title="depth, dead reckoning", label="depth (m)",
                                   cmap="viridis_r", vmin=lo, vmax=hi, **common),
        "depth_after": _panel_png(after, title="depth, optimised", label="depth (m)",
                                  cmap="viridis_r", vmin=lo, vmax=hi, **common),
        "consistency_before": _panel_png(grids.spread_before, title="consistency error, DR",
                                         label="std of line depths (m)", cmap="magma", vmin=0,
                                         vmax=smax, **common),
        "consistency_after": _panel_png(grids.spread_after, title="consistency error, optimised",
                                        label="std of line depths (m)", cmap="magma", vmin=0,
                                        vmax=smax, **common),
        "depth_difference": _panel_png(diff, title="depth after minus before",
                                       label="depth change (m)", cmap="RdBu_r", vmin=-dmax,
                                       vmax=dmax, **common),
    }


def _blueprint(eye_target: np.ndarray, span: float):
    import rerun.blueprint as rrb

    eye = rrb.EyeControls3D(kind=rrb.Eye3DKind.Orbital, look_target=eye_target,
                            position=eye_target + np.array([0.0, -0.55, 0.5]) * span,
                            eye_up=[0.0, 0.0, 1.0])
    hidden = {f"/after/loops/{_slug(v)}": rrb.EntityBehavior(visible=False)
              for v in VERDICT_COLOURS if v != "accepted"}
    hidden["/before/trajectory/truth"] = rrb.EntityBehavior(visible=False)
    titles = {"depth_before": "depth before", "depth_after": "depth after",
              "consistency_before": "consistency before", "consistency_after": "consistency after",
              "depth_difference": "after - before"}
    overview = rrb.Vertical(
        rrb.Horizontal(
            rrb.Spatial3DView(origin="/before", name="map before (dead reckoning)",
                              eye_controls=eye, overrides=hidden),
            rrb.Spatial3DView(origin="/after", name="map after (optimised)", eye_controls=eye,
                              overrides=hidden)),
        rrb.Horizontal(*[rrb.Spatial2DView(origin=f"/grids/{name}", name=titles[name])
                         for name in GRID_PANELS]),
        row_shares=[3, 2], name="before / after")
    whole = rrb.TimeAxis(view_range=rrb.TimeRange(start=rrb.TimeRangeBoundary.infinite(),
                                                   end=rrb.TimeRangeBoundary.infinite()))
    replay = rrb.Horizontal(
        rrb.Spatial3DView(origin="/replay", name="SLAM replay (scrub ping_time)", eye_controls=eye),
        rrb.Vertical(rrb.TimeSeriesView(origin="/plots/gamma", name="Gamma per scored loop",
                                        axis_x=whole),
                     rrb.TimeSeriesView(origin="/plots/icp_fitness",
                                        name="ICP fitness per verified loop", axis_x=whole),
                     rrb.TextDocumentView(origin="/info", name="survey")),
        column_shares=[3, 1], name="SLAM replay")
    loops = rrb.Horizontal(
        rrb.TextDocumentView(origin="/loops/table", name="loops"),
        rrb.Spatial3DView(origin="/loops/crops", name="loop crops (scrub the loop timeline)"),
        name="loops")
    return rrb.Blueprint(rrb.Tabs(overview, replay, loops, active_tab=0),
                         rrb.BlueprintPanel(state="collapsed"),
                         rrb.SelectionPanel(state="collapsed"),
                         rrb.TimePanel(timeline="ping_time", state="collapsed",
                                       play_state="following"))


def _tile_bounds(scene: Scene) -> np.ndarray:
    """Sounding offsets of the tiles: the pings nearest each keyframe (one tile without
    keyframes), so a sample per tile keeps every part of the survey."""
    pings = scene.keyframe_pings
    if len(pings) == 0:
        return scene.ping_offsets[[0, -1]]
    bounds = np.concatenate([[0], (pings[1:] + pings[:-1]) // 2 + 1, [len(scene.ping_time_s)]])
    return scene.ping_offsets[bounds]


def _sample_tiles(points: np.ndarray, bounds: np.ndarray, budget: int, seed: int
                  ) -> list[np.ndarray]:
    """Each tile's points sampled to an equal share of `budget` (all of a smaller tile)."""
    per = max(budget // max(len(bounds) - 1, 1), 50)
    return [_sample(points[a:b], per, seed + k) for k,
            (a, b) in enumerate(zip(bounds[:-1], bounds[1:]))]


def _tiles(scene: Scene, budget: int, seed: int, lo: float, hi: float
           ) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per keyframe, its tile of the DR soundings (a share of `budget`) in that keyframe's
    DR frame, and their depth colours (coloured all at once: one colour-map call a tile was
    a tenth of the recording's time on the Antarctica-sized survey)."""
    tiles = _sample_tiles(scene.before, _tile_bounds(scene), budget, seed)
    colours = np.split(_depth_colours(-np.concatenate(tiles)[:, 2], lo, hi),
                       np.cumsum([len(t) for t in tiles])[:-1])
    out = []
    for pts, rgb, pose in zip(tiles, colours, scene.keyframe_dr):
        inv = np.linalg.inv(pose)
        out.append((pts @ inv[:3, :3].T + inv[:3, 3], rgb))
    return out


def _replay_states(scene: Scene) -> Iterator[tuple[float, int, np.ndarray, int, int]]:
    """(time, keyframes so far, their poses, loops closed up to that keyframe, the first
    keyframe whose pose may differ from the state before) as the core saw them: at each
    keyframe's ping, the last window's estimate with odometry composed onto it up to that
    keyframe (as the core predicts it: only the new keyframe differs); at a window's last
    keyframe, iSAM2's estimate after the window's loops; at the last ping, the final solve.
    One state at a time: a list of them held 0.6 GB on the Antarctica-sized survey."""
    P, t = scene.keyframe_dr, scene.ping_time_s[scene.keyframe_pings]
    base, start = P[:1], 0
    for stop, est in scene.estimates:
        anchor = base[start - 1] @ np.linalg.inv(P[start - 1]) if start else np.eye(4)
        poses = np.concatenate([base[:start], anchor @ P[start:stop]])
        for k in range(start, stop - 1):
            yield float(t[k]), k + 1, poses[:k + 1], start, k
        yield float(t[stop - 1]), stop, est.astype(np.float64), stop, 0
        base, start = est.astype(np.float64), stop
    yield float(scene.ping_time_s[-1]), len(P), scene.keyframe_final, len(P), 0


def _log_replay(rec, rr, scene: Scene, origin: np.ndarray, *, budget: int, seed: int,
                lo: float, hi: float) -> None:
    """The SLAM replayed on the ping_time timeline, one state per keyframe (`_replay_states`):
    trajectory, accepted loops so far, and each keyframe's tile of the map placed by its
    estimated pose (logged again only when that moves). The trajectory and loops go as
    columns, one row a state, their colour and radius once (static): logged state by state
    they were most of the recording's time on the Antarctica-sized survey."""
    if not scene.estimates:
        return
    states, kind = _replay_states(scene), _time_kind(scene)
    pairs = np.array([[r.match, r.query] for r in scene.loops
                      if r.verdict in ("accepted", "dropped")], dtype=np.int64).reshape(-1, 2)
    tiles = _tiles(scene, budget, seed, lo, hi)
    last = np.zeros((len(scene.keyframe_dr), 4, 4))  # the pose each tile was last placed at
    rows: list[list[tuple[float, np.ndarray]]] = [[] for _ in tiles]
    times, strips, segments, closed_so_far = [], [], [], []
    shown = 0
    for time, n, est, closed, changed in states:
        xyz = (est[:, :3, 3] - origin).astype(np.float32)
        step = -(-n // _MAX_STRIP)  # long surveys: every step-th keyframe, and the newest
        times.append(time)
        strips.append(np.vstack([xyz[:-1:step], xyz[-1:]]) if step > 1 else xyz)
        ids = pairs[pairs[:, 1] < closed]
        segments.append(_segments(xyz, ids))
        closed_so_far.append(len(ids))
        if n > shown:  # tiles of the keyframes that arrived
            rec.set_time("ping_time", **{kind: time})
        for k in range(shown, n):
            tile, colours = tiles[k]
            rec.log(f"replay/map/kf{k:05d}", rr.Points3D(tile, colors=colours, radii=_POINT_RADIUS))
        now, before = est[changed:], last[changed:n]
        moved = changed + np.flatnonzero(
            (np.linalg.norm(now[:, :3, 3] - before[:, :3, 3], axis=1) > _TILE_MOVE_M)
            | (np.abs(now[:, :3, :3] - before[:, :3, :3]).max(axis=(1, 2)) > 1e-3)
            | (np.arange(changed, n) >= shown))
        for k in moved:
            rows[k].append((time, est[k]))
        last[moved] = est[moved]
        shown = n
    rec.reset_time()
    index = [rr.TimeColumn("ping_time", **{kind: times})]
    for entity, colour, radius in (
            ("replay/trajectory", TRAJECTORY_COLOURS["optimised"], _LINE_RADIUS),
            ("replay/loops", VERDICT_COLOURS["accepted"], _LOOP_RADIUS)):
        rec.log(entity, rr.LineStrips3D.from_fields(colors=[colour], radii=radius), static=True)
    rec.send_columns("replay/trajectory", indexes=index,
                     columns=rr.LineStrips3D.columns(strips=strips))
    rec.send_columns("replay/loops", indexes=index,
                     columns=rr.LineStrips3D.columns(strips=np.concatenate(segments))
                     .partition(closed_so_far))
    poses = np.array([pose for row in rows for _, pose in row]).reshape(-1, 4, 4)
    quaternions = Rotation.from_matrix(poses[:, :3, :3]).as_quat()  # one call, not one a tile
    ends = np.cumsum([len(row) for row in rows])
    for k, (row, end) in enumerate(zip(rows, ends)):  # tile k's placements: rows end - len..end
        if row:
            at = slice(end - len(row), end)
            rec.send_columns(f"replay/map/kf{k:05d}",
                             indexes=[rr.TimeColumn("ping_time", **{kind: [t for t, _ in row]})],
                             columns=rr.Transform3D.columns(translation=poses[at, :3, 3] - origin,
                                                            quaternion=quaternions[at]))


def _log_loops(rec, rr, scene: Scene, seed: int) -> None:
    """Gamma and fitness per loop on ping_time; the loop table; on the `loop` timeline the
    crops of up to MAX_CROP_LOOPS verified loops, the query before and after registration."""
    loops, kind = scene.loops, _time_kind(scene)
    if not loops:
        rec.log("loops/table", rr.TextDocument("No pair passed the Gamma threshold.",
                                               media_type="text/markdown"), static=True)
        return
    t = scene.ping_time_s
    rec.send_columns("plots/gamma",
                     indexes=[rr.TimeColumn("ping_time",
                                            **{kind: t[[r.query_ping for r in loops]]})],
                     columns=rr.Scalars.columns(scalars=[r.similarity.gamma for r in loops]))
    reg = [r for r in loops if r.verification is not None and np.isfinite(r.verification.fitness)]
    if reg:  # only loops that reached registration have a fitness
        rec.send_columns("plots/icp_fitness",
                         indexes=[rr.TimeColumn("ping_time",
                                                **{kind: t[[r.query_ping for r in reg]]})],
                         columns=rr.Scalars.columns(scalars=[r.verification.fitness for r in reg]))
    verified = [r for r in loops if r.verification is not None]
    rows = ["| loop | match kf | query kf | Gamma | verdict | fitness | correction (m) | weight | "
            "reason |",
            "| ---: | ---: | ---: | ---: | --- | ---: | ---: | ---: | --- |"]
    for n, r in enumerate(verified):
        v = r.verification
        rows.append(f"| {n} | {r.match} | {r.query} | {r.similarity.gamma:.3f} | {r.verdict} | "
                    f"{v.fitness:.3f} | {v.correction_m:.2f} | "
                    f"{'' if r.weight is None else f'{r.weight:.2f}'} | {r.reason} |")
    rest = len(loops) - len(verified)
    head = (f"{len(verified)} verified loops ({rest} more passed Gamma but were not verified). "
            f"Scrub the `loop` timeline to see loop n's crops: the match (grey), the query "
            f"where dead reckoning put it (red) and where registration put it (green).\n\n")
    rec.log("loops/table", rr.TextDocument(head + "\n".join(rows), media_type="text/markdown"),
            static=True)
    shown = np.unique(np.linspace(0, len(verified) - 1, min(len(verified), MAX_CROP_LOOPS))
                      .round().astype(int)) if verified else []
    P = scene.keyframe_dr
    for n in shown:
        r = verified[n]
        rec.set_time("loop", sequence=int(n))
        centre = P[r.match, :3, 3]
        match = scene.keyframe_crops[r.match] - centre
        query = scene.keyframe_crops[r.query]
        # measured T = T_match^-1 T_query, so the query's crop lands at P_match T P_query^-1
        moved = P[r.match] @ r.verification.T @ np.linalg.inv(P[r.query])
        after = query @ moved[:3, :3].T + moved[:3, 3] - centre
        for name, pts, colour in (("match", match, (170, 170, 170)),
                                  ("query_before", query - centre,
                                  (220, 40, 40)), ("query_after", after, (40, 200, 60))):
            rec.log(f"loops/crops/{name}",
                    rr.Points3D(_sample(pts, _CROP_POINTS, seed), colors=[colour],
                                                         radii=_POINT_RADIUS))
    rec.reset_time()


def write_recording(path: Path, scene: Scene, *, max_points: int, seed: int) -> Path:
    """Log `scene` and its blueprint into an .rrd file, written atomically.

    The recording goes to rerun's in-memory sink and we write its bytes ourselves: rerun's file
    sink never returns from `flush` on a full disk, and its writer thread then blocks the exit."""
    import rerun as rr

    rec = rr.RecordingStream("bathyslam", recording_id=f"bathyslam-{seed}")
    memory = rec.memory_recording()
    origin = np.array([*scene.trajectories["dr"][0, :2], 0.0])
    depth = -scene.before[:, 2]
    lo, hi = np.percentile(depth, [1, 99]) if len(depth) else (0.0, 1.0)
    for view in ("before", "after", "replay", "loops/crops"):
        rec.log(view, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    bounds = _tile_bounds(scene)
    for view, cloud in (("before", scene.before), ("after", scene.after)):
        pts = np.concatenate(_sample_tiles(cloud, bounds, max_points, seed)) - origin
        rec.log(f"{view}/map",
                rr.Points3D(pts, colors=_depth_colours(-(pts[:, 2] + origin[2]), lo, hi),
                                           radii=_POINT_RADIUS), static=True)
    for view, names in (("before", ("dr", "truth")), ("after", ("optimised", "truth"))):
        for name in names:
            if name in scene.trajectories:
                rec.log(f"{view}/trajectory/{name}", rr.LineStrips3D(
                    [scene.trajectories[name] - origin], colors=[TRAJECTORY_COLOURS[name]],
                    radii=_LINE_RADIUS), static=True)
    kf = scene.keyframe_final[:, :3, 3] - origin
    for verdict, colour in VERDICT_COLOURS.items():
        ids = np.array([[r.match, r.query] for r in scene.loops if r.verdict == verdict],
                       dtype=np.int64).reshape(-1, 2)
        rec.log(f"after/loops/{_slug(verdict)}",
                rr.LineStrips3D(_segments(kf, ids), colors=[colour],
                                                                 radii=_LOOP_RADIUS), static=True)
    for name, png in _panels(scene.grids, origin).items():
        rec.log(f"grids/{name}", rr.EncodedImage(contents=png, media_type="image/png"), static=True)
    e, n = scene.survey_origin_m
    own = "the survey's own (no CRS)"
    rec.log("info/origin", rr.TextDocument(
        f"Coordinates here are metres east / north / up of the first dead-reckoned ping, which "
        f"lies at ({origin[0]:.3f}, {origin[1]:.3f}) in the survey's local frame. The local "
        f"frame is {scene.crs or own}"
        f"{f' minus the origin E {e:.3f} N {n:.3f}' if scene.crs else ''}; add both for "
        f"CRS coordinates. Depths are positive down.", media_type="text/markdown"), static=True)
    _log_replay(rec, rr, scene, origin, budget=max_points // 4, seed=seed, lo=lo, hi=hi)
    _log_loops(rec, rr, scene, seed)
    span = float(max(np.ptp(kf[:, 0]) if len(kf) else 0, np.ptp(kf[:, 1]) if len(kf) else 0,
                     50.0))
    target = kf.mean(axis=0) if len(kf) else np.zeros(3)
    rec.send_blueprint(_blueprint(target, span))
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

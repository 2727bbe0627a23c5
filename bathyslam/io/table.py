"""A plain tabular survey: `navigation.{csv,parquet}` + `soundings.{csv,parquet}` in a folder.

navigation: one row per ping, columns `t_s, x_m, y_m, z_m, roll_rad, pitch_rad, heading_rad`
(ENU, heading = yaw from east, counter-clockwise; R = Rz(heading) Ry(pitch) Rx(roll)).
soundings: `ping` (0-based row of the navigation table) or `t_s` (a ping's time), and
`x_m, y_m, z_m`, in the vehicle frame or the world frame (`dataset.frame`).
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from bathyslam.errors import SurveyFormatError
from bathyslam.geometry import (euler_to_matrix, make_poses, matrix_to_euler,
                                world_to_vehicle_inplace)
from bathyslam.survey import Survey

log = logging.getLogger(__name__)

NAV_COLUMNS = ("t_s", "x_m", "y_m", "z_m", "roll_rad", "pitch_rad", "heading_rad")
SOUNDING_COLUMNS = ("x_m", "y_m", "z_m")


def _find(folder: Path, stem: str) -> Path:
    for suffix in (".parquet", ".csv"):
        if (folder / f"{stem}{suffix}").exists():
            return folder / f"{stem}{suffix}"
    raise SurveyFormatError(f"{folder}: no {stem}.csv or {stem}.parquet")


def read_columns(path: Path, required: tuple[str, ...], optional: tuple[str, ...] = ()
                 ) -> dict[str, np.ndarray]:
    """Numeric columns of a CSV (header row) or Parquet file, by name."""
    if path.stat().st_size == 0:
        raise SurveyFormatError(f"{path}: empty file (expected a header row)")
    parquet = path.suffix == ".parquet"
    try:  # pyarrow's CSV reader takes quoted fields and a byte-order mark as they come
        if parquet:
            import pyarrow.parquet as pq

            table = pq.read_table(path)
        else:
            import pyarrow.csv as pc

            table = pc.read_csv(path, parse_options=pc.ParseOptions(delimiter=","))
        names = [n.strip() for n in table.column_names]  # a header not in UTF-8 fails here
    except Exception as err:  # pyarrow raises many types for a corrupt file
        why = " ".join(str(err).split())
        kind = "Parquet file" if parquet else "CSV table"
        raise SurveyFormatError(f"{path}: not a readable {kind} ({why})"[:300]) from None
    get = lambda name: table.column(names.index(name)).to_numpy(zero_copy_only=False)  # noqa: E731
    missing = [c for c in required if c not in names]
    if missing:
        raise SurveyFormatError(f"{path}: missing column(s) {', '.join(missing)} "
                                f"(has {', '.join(names)})")
    out = {}
    for c in (*required, *optional):
        if c in names:
            try:
                out[c] = np.asarray(get(c), dtype=np.float64)
            except (ValueError, TypeError):
                raise SurveyFormatError(f"{path}: column {c} is not numeric") from None
    return out


def read_table(folder: str | Path, frame: str = "vehicle") -> Survey:
    """Read a tabular survey; soundings in `frame` ('vehicle' or 'world')."""
    folder = Path(folder)
    if not folder.is_dir():
        raise SurveyFormatError(f"{folder}: not a folder (expected navigation.* and soundings.*)")
    nav_path, snd_path = _find(folder, "navigation"), _find(folder, "soundings")
    nav = read_columns(nav_path, NAV_COLUMNS)
    for c in NAV_COLUMNS:
        bad = ~np.isfinite(nav[c])
        if bad.any():
            raise SurveyFormatError(f"{nav_path}: row {int(np.argmax(bad)) + 1}: {c} is NaN or "
                                    f"infinite")
    order = np.argsort(nav["t_s"], kind="stable")
    if np.any(np.diff(nav["t_s"][order]) == 0):
        raise SurveyFormatError(f"{nav_path}: two pings share a time stamp")
    if np.any(np.diff(order) < 0):
        log.warning("%s: pings are not in time order; sorted them", nav_path)
    snd = read_columns(snd_path, SOUNDING_COLUMNS, ("ping", "t_s"))
    if "ping" in snd:
        ping = snd["ping"]
        if np.any(ping != np.round(ping)) or np.any((ping < 0) | (ping >= len(order))):
            raise SurveyFormatError(f"{snd_path}: 'ping' must index a navigation row "
                                    f"(0..{len(order) - 1})")
        row = ping.astype(np.int64)
    elif "t_s" in snd:
        row = np.searchsorted(nav["t_s"][order], snd["t_s"])
        row = np.clip(row, 0, len(order) - 1)
        unmatched = nav["t_s"][order][row] != snd["t_s"]
        if unmatched.any():
            raise SurveyFormatError(f"{snd_path}: row {int(np.argmax(unmatched)) + 1}: t_s "
                                    "matches no ping of the navigation table")
        row = order[row]
    else:
        raise SurveyFormatError(f"{snd_path}: needs a 'ping' or a 't_s' column")
    rank = np.empty(len(order), dtype=np.int64)
    rank[order] = np.arange(len(order))
    ping_of = rank[row]
    xyz = np.column_stack([snd[c] for c in SOUNDING_COLUMNS])
    finite = np.all(np.isfinite(xyz), axis=1)
    xyz, ping_of = xyz[finite], ping_of[finite]
    sort = np.argsort(ping_of, kind="stable")
    xyz, ping_of = xyz[sort], ping_of[sort]
    counts = np.bincount(ping_of, minlength=len(order))
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    n = {c: nav[c][order] for c in NAV_COLUMNS}
    poses = make_poses(euler_to_matrix(n["roll_rad"], n["pitch_rad"], n["heading_rad"]),
                       np.column_stack([n["x_m"], n["y_m"], n["z_m"]]))
    if frame == "world":
        world_to_vehicle_inplace(xyz, poses, offsets)
    return Survey(ping_time_s=n["t_s"], soundings=xyz, ping_offsets=offsets, provided_poses=poses,
                  meta={"name": folder.name, "source": f"table {folder.name}",
                        "dropped": {"non_finite_soundings": int((~finite).sum())},
                        "vertical_reference": "the table's z (as it gives it)"})


def write_table(folder: str | Path, survey: Survey, poses: np.ndarray, fmt: str = "csv") -> Path:
    """Write a survey as navigation + soundings tables (vehicle frame)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    roll, pitch, heading = matrix_to_euler(poses[:, :3, :3])
    nav = {"t_s": survey.ping_time_s, "x_m": poses[:, 0, 3], "y_m": poses[:, 1, 3],
           "z_m": poses[:, 2, 3], "roll_rad": roll, "pitch_rad": pitch, "heading_rad": heading}
    snd = {"ping": survey.ping_index(), "x_m": survey.soundings[:, 0],
           "y_m": survey.soundings[:, 1], "z_m": survey.soundings[:, 2]}
    for stem, cols in (("navigation", nav), ("soundings", snd)):
        if fmt == "parquet":
            import pyarrow as pa
            import pyarrow.parquet as pq

            pq.write_table(pa.table(cols), folder / f"{stem}.parquet")
        else:
            np.savetxt(folder / f"{stem}.csv", np.column_stack(list(cols.values())),
                       delimiter=",", header=",".join(cols), comments="", fmt="%.17g")
    return folder

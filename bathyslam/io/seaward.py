"""Seaward site folders (the paper's rivers and lakes): `odom.csv` + `pcds/<stamp>.pcd`.

`odom.csv` is a ROS nav_msgs/Odometry topic exported to CSV; columns are found by header
name (`field.header.stamp`, `field.pose.pose.position.x`, ...) and fall back to the indices
the authors' code uses (2 = stamp in ns, 5-7 position, 8-11 quaternion xyzw). Each PCD is
one ping in the vehicle frame, named by its time stamp in seconds. A ping takes the
odometry pose interpolated at its time (linear position, slerp rotation); pings outside the
odometry's time span are dropped and counted.
"""

from __future__ import annotations

import csv
import logging
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from bathyslam.errors import SurveyFormatError
from bathyslam.geometry import make_poses
from bathyslam.io.pcd import read_pcd, write_pcd
from bathyslam.survey import Survey

log = logging.getLogger(__name__)

_NAMES = {
    "stamp": ("field.header.stamp", 2),
    "x": ("field.pose.pose.position.x", 5), "y": ("field.pose.pose.position.y", 6),
    "z": ("field.pose.pose.position.z", 7),
    "qx": ("field.pose.pose.orientation.x", 8), "qy": ("field.pose.pose.orientation.y", 9),
    "qz": ("field.pose.pose.orientation.z", 10), "qw": ("field.pose.pose.orientation.w", 11),
}


def read_odometry(path: Path) -> tuple[np.ndarray, np.ndarray, Rotation]:
    """(t_s (K,), positions (K, 3), rotations) from an odom.csv, sorted by time."""
    if not path.exists():
        raise SurveyFormatError(f"{path}: file not found")
    with open(path, newline="", encoding="utf-8-sig") as fh:
        rows = list(csv.reader(fh))
    if len(rows) < 2:
        raise SurveyFormatError(f"{path}: no odometry rows")
    header = [h.strip() for h in rows[0]]
    cols = {}
    for key, (name, index) in _NAMES.items():
        if name in header:
            cols[key] = header.index(name)
        elif index < len(header):
            cols[key] = index
        else:
            raise SurveyFormatError(f"{path}: missing column {name!r} (or index {index})")
    first = 2  # file line of the first data row
    if not any(name in header for name, _ in _NAMES.values()):
        if _is_float(header[0]):  # no header row at all: the first row is data
            rows, first = [[], *rows], 1
        log.warning("%s: no ROS column names in the first row; using the authors' column "
                    "indices (2 = stamp, 5-7 position, 8-11 quaternion)", path)
    table = np.empty((len(rows) - 1, len(_NAMES)))
    for r, row in enumerate(rows[1:], start=first):
        try:
            table[r - first] = [float(row[cols[k]]) for k in _NAMES]
        except (ValueError, IndexError):
            raise SurveyFormatError(f"{path}: line {r}: not a complete numeric odometry "
                                    "row") from None
    if not np.all(np.isfinite(table)):
        bad = int(np.argmax(~np.isfinite(table).all(axis=1))) + first
        raise SurveyFormatError(f"{path}: line {bad}: NaN or infinite odometry value")
    t = table[:, 0] * 1e-9
    order = np.argsort(t, kind="stable")
    if np.any(np.diff(order) < 0):
        log.warning("%s: odometry rows are not in time order; sorted them", path)
    table, t = table[order], t[order]
    keep = np.concatenate([[True], np.diff(t) > 0])
    if not keep.all():
        log.warning("%s: %d odometry rows repeat an earlier time stamp; kept the first of each",
                    path, int((~keep).sum()))
    table, t = table[keep], t[keep]
    quat = table[:, 4:8]
    norm = np.linalg.norm(quat, axis=1)
    if np.any(norm < 1e-6):
        raise SurveyFormatError(f"{path}: zero orientation quaternion")
    return t, table[:, 1:4], Rotation.from_quat(quat / norm[:, None])


def read_seaward(folder: str | Path) -> Survey:
    """Read a Seaward site folder into a Survey with provided poses."""
    folder = Path(folder)
    if not folder.is_dir():
        raise SurveyFormatError(f"{folder}: not a folder (expected odom.csv and pcds/)")
    t_odom, p_odom, r_odom = read_odometry(folder / "odom.csv")
    pcd_dir = folder / "pcds"
    files = sorted(pcd_dir.glob("*.pcd")) if pcd_dir.is_dir() else []
    if not files:
        raise SurveyFormatError(f"{pcd_dir}: no .pcd files")
    try:
        stamps = np.array([float(f.stem) for f in files])
    except ValueError:
        bad = next(f for f in files if not _is_float(f.stem))
        raise SurveyFormatError(f"{bad}: file name is not a time stamp") from None
    order = np.argsort(stamps)
    stamps, files = stamps[order], [files[i] for i in order]
    inside = (stamps >= t_odom[0]) & (stamps <= t_odom[-1])
    if not inside.any():
        raise SurveyFormatError(f"{folder}: no ping lies within the odometry's time span "
                                f"({t_odom[0]:.3f} .. {t_odom[-1]:.3f} s)")
    dropped = {"outside_odometry": int((~inside).sum()), "non_finite_soundings": 0}
    stamps = stamps[inside]
    files = [f for f, ok in zip(files, inside) if ok]
    clouds = []
    for f in files:
        pts = read_pcd(f)
        finite = np.all(np.isfinite(pts), axis=1)
        dropped["non_finite_soundings"] += int((~finite).sum())
        clouds.append(pts[finite])
    counts = np.array([len(c) for c in clouds], dtype=np.int64)
    position = np.stack([np.interp(stamps, t_odom, p_odom[:, c]) for c in range(3)], axis=1)
    rotation = Slerp(t_odom, r_odom)(stamps).as_matrix() if len(t_odom) > 1 else \
        np.repeat(r_odom.as_matrix(), len(stamps), axis=0)
    return Survey(ping_time_s=stamps,
                  soundings=np.concatenate(clouds) if clouds else np.zeros((0, 3)),
                  ping_offsets=np.concatenate([[0], np.cumsum(counts)]),
                  provided_poses=make_poses(rotation, position),
                  meta={"name": folder.name, "source": f"seaward {folder.name}", "dropped": dropped,
                        "vertical_reference": "the odometry's z (as the dataset gives it)"})


def _is_float(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def write_seaward(folder: str | Path, survey: Survey, poses: np.ndarray) -> Path:
    """Write a survey as a Seaward site (odometry at the ping times), for tests and demos."""
    folder = Path(folder)
    (folder / "pcds").mkdir(parents=True, exist_ok=True)
    q = Rotation.from_matrix(poses[:, :3, :3]).as_quat()
    header = ["%time", "field.header.seq", "field.header.stamp", "field.header.frame_id",
              "field.child_frame_id",
              *[_NAMES[k][0] for k in ("x", "y", "z", "qx", "qy", "qz", "qw")]]
    with open(folder / "odom.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(header)
        for k, t in enumerate(survey.ping_time_s):
            ns = int(round(t * 1e9))
            w.writerow([ns, k, ns, "odom", "base_link", *(repr(float(v)) for v in poses[k, :3, 3]),
                        *(repr(float(v)) for v in q[k])])
    for k, t in enumerate(survey.ping_time_s):
        write_pcd(folder / "pcds" / f"{t:.6f}.pcd", survey.ping_soundings(k))
    return folder

"""Absolute position fixes from a CSV file (`dataset.fixes`): surface GNSS, USBL.

A header row, then one fix a row: `time` (POSIX seconds on the survey's clock), either
`lat,lon` (WGS84 degrees, projected into the survey's CRS) or `x,y` (metres in the survey's
own CRS or frame, as its pings), and `sigma_m` (1 sigma, horizontal, per axis). Other columns
are ignored. Fixes outside the survey's time span are dropped and counted; a file none of
whose fixes falls inside it is an error (a clock or a file of another survey).
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from bathyslam.errors import SurveyFormatError
from bathyslam.outputs import atomic_path
from bathyslam.survey import FixData, Survey

MAX_FIXES = 10_000_000  # a fix a second for four months: more is not a fix file


def read_fixes(path: Path, survey: Survey) -> tuple[FixData, int]:
    """The fixes of `path` within the survey's time span in its local frame, and how many
    were dropped outside it; one-line SurveyFormatErrors name the file and row."""
    path = Path(path)
    if not path.is_file():
        raise SurveyFormatError(f"{path}: fixes file not found")
    try:
        with path.open(newline="", encoding="utf-8-sig") as fh:  # a BOM is not in the header
            rows = csv.reader(fh)
            header = [h.strip().lower() for h in next(rows, [])]
            columns = _columns(path, header)
            values = []
            for n, row in enumerate(rows, start=2):
                if not any(cell.strip() for cell in row):
                    continue
                if len(values) >= MAX_FIXES:
                    raise SurveyFormatError(f"{path}: more than {MAX_FIXES:,} fixes")
                values.append(_row(path, n, row, columns))
    except UnicodeDecodeError as err:
        raise SurveyFormatError(f"{path}: not UTF-8 text (byte {err.start})") from None
    except csv.Error as err:
        raise SurveyFormatError(f"{path}: not a CSV file ({err})") from None
    if not values:
        raise SurveyFormatError(f"{path}: no fixes after the header")
    t, a, b, sigma = np.array(values).T
    order = np.argsort(t, kind="stable")
    t, a, b, sigma = t[order], a[order], b[order], sigma[order]
    x, y = _local(path, survey, columns, a, b)
    inside = (t >= survey.ping_time_s[0]) & (t <= survey.ping_time_s[-1])
    if not inside.any():
        raise SurveyFormatError(
            f"{path}: none of its {len(t)} fixes (t = {t[0]:.1f} .. {t[-1]:.1f} s) lies within "
            f"the survey's pings (t = {survey.ping_time_s[0]:.1f} .. {survey.ping_time_s[-1]:.1f} "
            "s): `time` must be POSIX seconds on the survey's clock")
    return (FixData(t_s=t[inside], xy_m=np.column_stack([x, y])[inside], sigma_m=sigma[inside]),
            int((~inside).sum()))


def _columns(path: Path, header: list[str]) -> tuple[str, ...]:
    """The columns a fix is read from: time, the two coordinates, sigma_m."""
    for pair in (("lat", "lon"), ("x", "y")):
        if set(pair) <= set(header):
            names = ("time", *pair, "sigma_m")
            missing = [c for c in names if c not in header]
            if missing:
                raise SurveyFormatError(f"{path}: no column {missing[0]!r} in the header "
                                        f"({','.join(header)})")
            return tuple(str(header.index(c)) for c in names) + pair
    raise SurveyFormatError(f"{path}: the header ({','.join(header) or 'empty'}) needs time, "
                            "either lat,lon or x,y, and sigma_m")


def _row(path: Path, n: int, row: list[str], columns: tuple[str, ...]) -> tuple[float, ...]:
    index = [int(c) for c in columns[:4]]
    try:
        t, a, b, sigma = (float(row[i]) for i in index)
    except (IndexError, ValueError):
        raise SurveyFormatError(f"{path}: row {n}: expected numbers in time, {columns[4]}, "
                                f"{columns[5]}, sigma_m; got {','.join(row)[:80]!r}") from None
    if not np.isfinite([t, a, b, sigma]).all():
        raise SurveyFormatError(f"{path}: row {n}: NaN or infinity")
    if sigma <= 0:
        raise SurveyFormatError(f"{path}: row {n}: sigma_m must be > 0, got {sigma:g}")
    if columns[4] == "lat" and not (-90 <= a <= 90 and -180 <= b <= 360):
        raise SurveyFormatError(f"{path}: row {n}: lat {a:g}, lon {b:g} is not on the Earth")
    return t, a, b, sigma


def _local(path: Path, survey: Survey, columns: tuple[str, ...], a: np.ndarray, b: np.ndarray
           ) -> tuple[np.ndarray, np.ndarray]:
    """The fixes' coordinates in the survey's local frame."""
    from bathyslam.crs import Georef

    origin = survey.meta.get("origin_m", (0.0, 0.0))
    if columns[4] == "x":
        return a - origin[0], b - origin[1]
    crs = survey.meta.get("crs")
    if crs is None:
        raise SurveyFormatError(f"{path}: lat,lon fixes need the survey's CRS, and this survey "
                                "has none (set dataset.crs, or give the fixes as x,y)")
    return Georef(crs, tuple(origin)).project(a, b)


def write_fixes(path: Path, fixes: FixData, origin_m: tuple[float, float] = (0.0, 0.0)) -> Path:
    """fixes.csv with time, x, y (the survey's frame: local plus `origin_m`) and sigma_m."""
    with atomic_path(path) as tmp:
        with open(tmp, "w", newline="") as fh:
            out = csv.writer(fh)
            out.writerow(["time", "x", "y", "sigma_m"])
            for t, (x, y), s in zip(fixes.t_s, fixes.xy_m, fixes.sigma_m):
                out.writerow([f"{t:.3f}", f"{x + origin_m[0]:.3f}", f"{y + origin_m[1]:.3f}",
                              f"{s:g}"])
    return path

"""Read a BAG 1.x seabed grid (Bathymetric Attributed Grid: HDF5 with an ISO XML record).

Only what a terrain needs: the elevation grid (z up, metres; the nodata value 1e6 becomes
NaN), its node spacing and the south-west corner from the XML's `cornerPoints` (in the
smXML of BAG 1.0-1.4 or the ISO 19139 of 1.5 on, as GDAL and bathyslam write it). Rows run
south to north, as the BAG specification lays them out. h5py comes with the `formats` extra.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bathyslam.errors import SurveyFormatError
from bathyslam.extras import require

NODATA = 1.0e6


@dataclass(frozen=True)
class SeabedGrid:
    """Heights (ny, nx), z up, NaN where the grid is empty; node (0, 0) at (x0, y0)."""

    heights: np.ndarray
    x0: float
    y0: float
    resolution_m: float
    source: str


def read_bag(path: str | Path) -> SeabedGrid:
    """The elevation layer of a BAG file, with one-line errors for anything unreadable."""
    h5py = require("h5py", "reading a BAG grid")
    path = Path(path)
    if not path.is_file():
        raise SurveyFormatError(f"{path}: BAG grid not found")
    try:
        with h5py.File(path, "r") as f:
            if "BAG_root/elevation" not in f or "BAG_root/metadata" not in f:
                raise SurveyFormatError(f"{path}: not a BAG grid (no BAG_root/elevation and "
                                        "BAG_root/metadata)")
            z = np.asarray(f["BAG_root/elevation"][...], dtype=np.float64)
            xml = b"".join(np.asarray(f["BAG_root/metadata"][...]).ravel().tolist())
    except OSError as err:
        raise SurveyFormatError(f"{path}: not a readable HDF5/BAG file ({err})") from None
    if z.ndim != 2 or min(z.shape) < 2:
        raise SurveyFormatError(f"{path}: BAG elevation is {z.shape}, not a 2-D grid")
    text = xml.decode("utf-8", errors="replace")
    # BAG 1.0-1.4 write smXML elements, 1.5 on ISO 19139's gmd/gco ones
    corners = re.search(r"<(?:gmd:)?cornerPoints>.*?<gml:coordinates[^>]*>([^<]+)"
                        r"</gml:coordinates>", text, re.S)
    spacing = re.search(r"<(?:gmd:)?resolution>.*?<(?:smXML:value|gco:Measure[^>]*)>([^<]+)<",
                        text, re.S)
    if corners is None or spacing is None:
        raise SurveyFormatError(f"{path}: BAG metadata lacks cornerPoints or resolution")
    try:
        (x0, y0), (x1, y1) = (tuple(float(v) for v in p.split(","))
                              for p in corners.group(1).split())
        resolution = float(spacing.group(1))
    except ValueError:
        raise SurveyFormatError(f"{path}: BAG cornerPoints {corners.group(1)!r} are not two "
                                "x,y pairs") from None
    ny, nx = z.shape
    expected = ((nx - 1) * resolution, (ny - 1) * resolution)
    if not (resolution > 0 and np.allclose((x1 - x0, y1 - y0), expected, rtol=1e-3,
                                           atol=resolution)):
        raise SurveyFormatError(f"{path}: BAG corners span {x1 - x0:.1f} x {y1 - y0:.1f} m, not "
                                f"the {expected[0]:.1f} x {expected[1]:.1f} m of {nx} x {ny} "
                                f"nodes at {resolution} m")
    z[~np.isfinite(z) | (np.abs(z) >= 0.99 * NODATA)] = np.nan
    if np.isnan(z).all():
        raise SurveyFormatError(f"{path}: BAG elevation has no data")
    return SeabedGrid(heights=z, x0=x0, y0=y0, resolution_m=resolution, source=str(path))

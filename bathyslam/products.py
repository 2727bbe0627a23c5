"""Georeferenced products of a run, in the survey's CRS: depth grids as GeoTIFF (rasterio)
and the corrected soundings as LAZ (laspy + lazrs).

Both add the survey origin back to the local frame, so GDAL, QGIS, PDAL and CloudCompare place
them on the Earth; a survey without a CRS (simulated, or projected input with `dataset.crs:
auto`) gets products in its own frame and no CRS.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Iterator

import numpy as np

from bathyslam.errors import BathyslamError
from bathyslam.outputs import atomic_path
from bathyslam.run_folder import FolderLock, record_files, require_complete

if TYPE_CHECKING:
    from bathyslam.mapping import SoundingFields

NODATA = -9999.0
MAX_CELLS = 200_000_000  # 2.4 GB of float32 bands: a grid this large means an outlier
CHUNK = 1 << 21  # soundings handled at a time where a whole survey's temporaries would not fit


@dataclass(frozen=True)
class DepthGrid:
    """Per cell: mean depth (positive down), its standard deviation and the sounding count;
    row 0 is the northern edge, as GeoTIFF stores it."""

    mean: np.ndarray
    std: np.ndarray
    count: np.ndarray
    west_m: float  # projected easting of the western edge
    north_m: float  # projected northing of the northern edge
    cell_m: float


def grid_depth(world: np.ndarray, cell_m: float, origin_m: tuple[float, float]) -> DepthGrid:
    """Grid local-frame soundings on cells aligned to multiples of `cell_m` in the CRS, in
    chunks of soundings (two passes: the means, then the spread about them)."""
    x, y = world[:, 0], world[:, 1]
    west = np.floor((x.min() + origin_m[0]) / cell_m) * cell_m
    south = np.floor((y.min() + origin_m[1]) / cell_m) * cell_m
    cols = int((x.max() + origin_m[0] - west) // cell_m) + 1
    rows = int((y.max() + origin_m[1] - south) // cell_m) + 1
    if rows * cols > MAX_CELLS:
        raise BathyslamError(f"depth grid of {rows:,} x {cols:,} cells at {cell_m:g} m: the "
                             "soundings span an implausible area (an outlier?); raise "
                             "mapping.grid_cell_m")

    def chunks() -> Iterator[tuple[np.ndarray, np.ndarray]]:  # (flat cell, depth) per chunk
        for lo in range(0, len(world), CHUNK):
            part = world[lo:lo + CHUNK]
            from_south = (part[:, 1] + origin_m[1] - south) // cell_m
            i = rows - 1 - from_south.astype(np.int64)  # row 0 is the northern edge
            j = ((part[:, 0] + origin_m[0] - west) // cell_m).astype(np.int64)
            yield i * cols + j, -part[:, 2]

    size = rows * cols
    count, total = np.zeros(size), np.zeros(size)
    for flat, depth in chunks():
        count += np.bincount(flat, minlength=size)
        total += np.bincount(flat, weights=depth, minlength=size)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = total / count
        squares = np.zeros(size)
        for flat, depth in chunks():
            squares += np.bincount(flat, weights=(depth - mean[flat]) ** 2, minlength=size)
        var = squares / count
    empty = count == 0
    mean[empty], var[empty] = NODATA, NODATA
    std = np.where(empty, NODATA, np.sqrt(np.maximum(var, 0)))
    shape = (rows, cols)
    return DepthGrid(mean.reshape(shape).astype(np.float32), std.reshape(shape).astype(np.float32),
                     count.reshape(shape).astype(np.float32), float(west),
                     float(south + rows * cell_m), float(cell_m))


def write_geotiff(path: Path, grid: DepthGrid, crs: str | None) -> Path:
    """Three float32 bands (mean depth, std, count; nodata -9999), deflate-compressed, tiled."""
    import rasterio
    from rasterio.transform import from_origin

    rows, cols = grid.mean.shape
    profile = dict(driver="GTiff", height=rows, width=cols, count=3, dtype="float32",
                   nodata=NODATA, crs=crs, compress="deflate", tiled=cols >= 256 and rows >= 256,
                   transform=from_origin(grid.west_m, grid.north_m, grid.cell_m, grid.cell_m))
    with atomic_path(path) as tmp:
        with rasterio.open(tmp, "w", **profile) as dst:
            for band, (name, data) in enumerate((("mean depth (m, positive down)", grid.mean),
                                                 ("depth standard deviation (m)", grid.std),
                                                 ("soundings per cell", grid.count)), start=1):
                dst.write(data, band)
                dst.set_band_description(band, name)
            dst.update_tags(units="m", depth="positive down", software="bathyslam")
    return path


def write_laz(path: Path, world: np.ndarray, *, origin_m: tuple[float, float], crs: str | None,
              ping: np.ndarray, line: np.ndarray, time_s: np.ndarray) -> Path:
    """LAS 1.4 point format 6, LAZ-compressed: millimetre coordinates in the CRS, GPS time
    (adjusted standard GPS time when the pings carry POSIX stamps), the survey line as point
    source (0 = in a turn) and the ping index as an extra dimension."""
    import laspy

    header = laspy.LasHeader(point_format=6, version="1.4")
    header.add_extra_dim(laspy.ExtraBytesParams(name="ping", type=np.uint32,
                                                description="ping index"))
    header.scales = np.array([0.001, 0.001, 0.001])
    header.offsets = np.array([origin_m[0], origin_m[1], 0.0])
    if crs is not None:
        from pyproj import CRS

        header.add_crs(CRS.from_user_input(crs))
    posix = len(time_s) and time_s.min() > 1e8
    if posix:  # GPS epoch 1980-01-06, 18 leap seconds since, minus 1e9 (adjusted standard)
        header.global_encoding.gps_time_type = laspy.header.GpsTimeType.STANDARD
    with atomic_path(path) as tmp, laspy.open(str(tmp), mode="w", header=header) as writer:
        for lo in range(0, len(world), CHUNK):  # in chunks: the whole survey at once took 1.8 GB
            hi = min(lo + CHUNK, len(world))
            points = laspy.ScaleAwarePointRecord.zeros(hi - lo, header=header)
            points.x, points.y = world[lo:hi, 0] + origin_m[0], world[lo:hi, 1] + origin_m[1]
            points.z = world[lo:hi, 2]
            t = time_s[lo:hi]
            points.gps_time = t - 315_964_800.0 + 18.0 - 1e9 if posix else t
            points.point_source_id = np.clip(line[lo:hi] + 1, 0, 65535).astype(np.uint16)
            points.ping = ping[lo:hi].astype(np.uint32)
            writer.write_points(points)
    return path


def write_products(path_of: Callable[[str], Path], survey, name: str, world: np.ndarray,
                   fields: SoundingFields, *, grid_cell_m: float, laz: bool = False) -> list[str]:
    """map_<name>.tif and (with `laz`) soundings_<name>.laz of one map of a run, each at
    `path_of(file)`, the soundings' fields in the LAZ; returns the files written."""
    crs, origin = survey.meta.get("crs"), tuple(survey.meta.get("origin_m", (0.0, 0.0)))
    files = [f"map_{name}.tif"]
    write_geotiff(path_of(files[0]), grid_depth(world, grid_cell_m, origin), crs)
    if laz:
        files.append(f"soundings_{name}.laz")
        write_laz(path_of(files[1]), world, origin_m=origin, crs=crs, ping=fields.ping,
                  line=fields.line, time_s=fields.time_s)
    return files


def products_entry(survey, grid_cell_m: float, files: list[str]) -> dict:
    """report.json's account of the products: which files, in which CRS, at what cell size."""
    return {"crs": survey.meta.get("crs"), "origin_m": list(survey.meta.get("origin_m", (0.0, 0.0))),
            "grid_cell_m": grid_cell_m, "files": files}


def export_run(run_dir: Path, crs: str | None = None) -> dict:
    """Write a run's GeoTIFFs and LAZ again from its PLY maps and report.json, in its CRS or
    reprojected to `crs` (for a run without a CRS, `crs` names the one its coordinates are in)."""
    run_dir = Path(run_dir)
    require_complete(run_dir)
    with FolderLock(run_dir):
        out = _export(run_dir, crs)
        record_files(run_dir, out["files"])
    return out


def _export(run_dir: Path, crs: str | None) -> dict:
    from bathyslam.crs import parse_crs, reproject
    from bathyslam.io.ply import read_ply

    try:
        report = json.loads((run_dir / "report.json").read_text())
        products = report["stages"]["mapping"]["products"]
    except (OSError, ValueError, KeyError):
        raise BathyslamError(f"{run_dir}: not a finished bathyslam run (no report.json with "
                             "mapping products)") from None
    src, origin = products["crs"], tuple(products["origin_m"])
    dst = parse_crs(crs) if crs else src
    maps = {}
    for name in ("map_before", "map_after"):
        if not (run_dir / f"{name}.ply").exists():
            raise BathyslamError(f"{run_dir / (name + '.ply')}: missing (the run had "
                                 "mapping.write_ply: false)")
        v = read_ply(run_dir / f"{name}.ply")
        maps[name] = v
    first = maps["map_after"]
    if src is not None and dst != src:
        for v in maps.values():
            v["x"], v["y"] = reproject(v["x"] + origin[0], v["y"] + origin[1], src, dst)
        origin = (float(np.round(first["x"][0])), float(np.round(first["y"][0])))
        for v in maps.values():
            v["x"], v["y"] = v["x"] - origin[0], v["y"] - origin[1]
    cell = products["grid_cell_m"]
    out = {"crs": dst, "origin_m": list(origin), "grid_cell_m": cell, "files": []}
    for name, v in maps.items():
        world = np.column_stack([v["x"], v["y"], v["z"]])
        write_geotiff(run_dir / f"{name}.tif", grid_depth(world, cell, origin), dst)
        out["files"].append(f"{name}.tif")
    world = np.column_stack([first["x"], first["y"], first["z"]])
    write_laz(run_dir / "soundings_after.laz", world, origin_m=origin, crs=dst, ping=first["ping"],
              line=first["line"], time_s=first["time"])
    out["files"].append("soundings_after.laz")
    return out

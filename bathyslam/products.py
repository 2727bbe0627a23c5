"""Georeferenced products of a run, in the survey's CRS: depth grids as GeoTIFF (rasterio)
and the corrected soundings as LAZ (laspy + lazrs).

Both add the survey origin back to the local frame, so GDAL, QGIS, PDAL and CloudCompare place
them on the Earth; a survey without a CRS (simulated, or projected input with `dataset.crs:
auto`) gets products in its own frame and no CRS.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Iterator

import numpy as np

from bathyslam.clock import adjusted_gps_time, is_posix
from bathyslam.errors import BathyslamError
from bathyslam.outputs import atomic_path, write_json
from bathyslam.run_folder import FolderLock, record_files, require_complete

if TYPE_CHECKING:
    from bathyslam.mapping import SoundingFields

NODATA = -9999.0
BATHYMETRY_CLASS = 40  # ASPRS LAS 1.4 (R15): bathymetry
MAX_CELLS = 200_000_000  # 2.4 GB of float32 bands: a grid this large means an outlier
CHUNK = 1 << 21  # soundings handled at a time where a whole survey's temporaries would not fit


@dataclass(frozen=True)
class Vertical:
    """How z is written: as depth (positive down) or elevation (positive up), and what it is
    measured from (the survey's `vertical_reference`: the readers say, e.g. the water line)."""

    convention: str = "depth"  # "depth" | "elevation"
    reference: str = "unknown"

    def z(self, world_z: np.ndarray) -> np.ndarray:
        """z in this convention of local-frame (up) heights."""
        return -world_z if self.convention == "depth" else world_z

    def crs(self, horizontal: str):
        """The horizontal CRS compounded with this z: a vertical CRS whose datum is the
        reference and whose axis points down (depth) or up (elevation); for the LAS WKT."""
        from pyproj import CRS
        from pyproj.crs import CompoundCRS

        down = self.convention == "depth"
        vertical = CRS.from_json_dict({
            "type": "VerticalCRS", "name": f"{self.convention} re {self.reference}",
            "datum": {"type": "VerticalReferenceFrame", "name": self.reference},
            "coordinate_system": {"subtype": "vertical", "axis": [{
                "name": "Depth" if down else "Gravity-related height",
                "abbreviation": "D" if down else "H", "direction": "down" if down else "up",
                "unit": "metre"}]}})
        base = CRS.from_user_input(horizontal)
        return CompoundCRS(name=f"{base.name} + {vertical.name}", components=[base, vertical])

    @property
    def label(self) -> str:
        sense = "positive down" if self.convention == "depth" else "positive up"
        return f"{self.convention} (m, {sense}, re {self.reference})"


@dataclass(frozen=True)
class DepthGrid:
    """Per cell: mean height (z up, as the soundings), its standard deviation and the
    sounding count; row 0 is the northern edge, as GeoTIFF stores it. Coordinates are the
    CRS's (metres, or degrees for a geographic one)."""

    mean: np.ndarray
    std: np.ndarray
    count: np.ndarray
    west: float  # x of the western edge
    north: float  # y of the northern edge
    cell: tuple[float, float]  # (x, y) size of a cell

    def filled(self) -> float:
        """Share of the cells with a sounding, of those inside the soundings' convex hull:
        how much of the surveyed area the grid covers (a dotted grid is far below 1)."""
        from matplotlib.path import Path as Polygon
        from scipy.spatial import ConvexHull, QhullError

        rows, cols = np.nonzero(self.count > 0)
        if len(rows) < 3:
            return 1.0 if len(rows) else 0.0
        corners = np.concatenate([np.column_stack([cols + a, rows + b])
                                  for a in (0, 1) for b in (0, 1)]).astype(np.float64)
        try:
            hull = Polygon(corners[ConvexHull(corners).vertices])
        except QhullError:  # all in a line: every cell on it counts
            return 1.0
        r, c = np.mgrid[0:self.count.shape[0], 0:self.count.shape[1]]
        inside = hull.contains_points(np.column_stack([c.ravel() + 0.5, r.ravel() + 0.5]))
        return float((self.count.ravel()[inside] > 0).mean()) if inside.any() else 1.0


def grid_depth(world: np.ndarray, cell: float | tuple[float, float],
               origin: tuple[float, float]) -> DepthGrid:
    """Grid local-frame soundings on cells aligned to multiples of the cell in the CRS (a
    cell's (x, y) size, or one size for square cells), in chunks of soundings (two passes:
    the means, then the spread about them)."""
    cx, cy = (cell, cell) if np.isscalar(cell) else cell
    x, y = world[:, 0], world[:, 1]
    west = np.floor((x.min() + origin[0]) / cx) * cx
    south = np.floor((y.min() + origin[1]) / cy) * cy
    cols = int((x.max() + origin[0] - west) // cx) + 1
    rows = int((y.max() + origin[1] - south) // cy) + 1
    if rows * cols > MAX_CELLS:
        raise BathyslamError(f"depth grid of {rows:,} x {cols:,} cells at {cx:g} x {cy:g}: the "
                             "soundings span an implausible area (an outlier?); raise "
                             "mapping.grid_cell_m")

    def chunks() -> Iterator[tuple[np.ndarray, np.ndarray]]:  # (flat cell, height) per chunk
        for lo in range(0, len(world), CHUNK):
            part = world[lo:lo + CHUNK]
            from_south = (part[:, 1] + origin[1] - south) // cy
            i = rows - 1 - from_south.astype(np.int64)  # row 0 is the northern edge
            j = ((part[:, 0] + origin[0] - west) // cx).astype(np.int64)
            yield i * cols + j, part[:, 2]

    size = rows * cols
    count, total = np.zeros(size), np.zeros(size)
    for flat, z in chunks():
        count += np.bincount(flat, minlength=size)
        total += np.bincount(flat, weights=z, minlength=size)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = total / count
        squares = np.zeros(size)
        for flat, z in chunks():
            squares += np.bincount(flat, weights=(z - mean[flat]) ** 2, minlength=size)
        var = squares / count
    empty = count == 0
    std = np.sqrt(np.maximum(var, 0))
    mean[empty], std[empty] = np.nan, np.nan
    shape = (rows, cols)
    return DepthGrid(mean.reshape(shape), std.reshape(shape),
                     count.reshape(shape).astype(np.float32),
                     float(west), float(south + rows * cy), (float(cx), float(cy)))


def write_geotiff(path: Path, grid: DepthGrid, crs: str | None, vertical: Vertical) -> Path:
    """A Cloud-Optimized GeoTIFF (GDAL's COG driver: tiled, deflate, overviews) of three
    float32 bands, each described with its unit: the depth or elevation (`vertical`), its
    standard deviation (not yet a TPU: the spread of the cell's soundings) and the count."""
    import rasterio
    from rasterio.transform import from_origin

    rows, cols = grid.mean.shape
    profile = dict(driver="COG", height=rows, width=cols, count=3, dtype="float32",
                   nodata=NODATA, crs=crs, compress="deflate", overview_resampling="average",
                   blocksize=256,
                   transform=from_origin(grid.west, grid.north, *grid.cell))
    bands = ((vertical.label, vertical.z(grid.mean), "metre"),
             ("standard deviation of the cell's soundings (m; not an uncertainty model)",
              grid.std, "metre"), ("soundings per cell", grid.count, ""))
    with atomic_path(path) as tmp, _whole(path):
        with rasterio.open(tmp, "w", **profile) as dst:
            for band, (name, data, unit) in enumerate(bands, start=1):
                dst.write(np.where(np.isfinite(data) & (grid.count > 0), data, NODATA)
                          .astype(np.float32), band)
                dst.set_band_description(band, name)
                dst.set_band_unit(band, unit)
            dst.update_tags(vertical=vertical.convention,
                            vertical_reference=vertical.reference, software="bathyslam")
        _read_back(tmp)
    return path


@contextmanager
def _whole(path: Path) -> Iterator[None]:
    """GDAL's errors while a raster is written or read back, as one line naming `path`."""
    from rasterio._err import CPLE_BaseError  # GDAL's own errors: rasterio exports no alias
    from rasterio.errors import RasterioError

    try:
        yield
    except (RasterioError, CPLE_BaseError) as err:
        raise BathyslamError(f"{path}: could not be written whole (full disk or file size "
                             f"limit?): {' '.join(str(err).split())[:200]}") from None


def _read_back(tmp: Path) -> None:
    """Read every band of a raster just written: GDAL only warns when a write fails (a full
    disk, a file size limit), which would leave a truncated file behind a clean exit."""
    import rasterio

    with rasterio.open(tmp) as src:
        for band in range(1, src.count + 1):
            src.read(band)


BAG_NODATA = 1.0e6  # the Open Navigation Surface's "no data"


def write_bag(path: Path, grid: DepthGrid, crs: str, vertical: Vertical) -> Path:
    """A BAG 1.6 (Open Navigation Surface; GDAL's BAG driver): elevation (positive up, as BAG
    has it, whatever `mapping.vertical` says) and as its uncertainty the standard deviation of
    the cell's soundings, declared so (`rawStdDev`); the vertical datum in its WKT."""
    import rasterio
    from rasterio._env import GDALDataFinder
    from rasterio.transform import from_origin

    up = Vertical("elevation", vertical.reference)
    rows, cols = grid.mean.shape
    empty = ~(np.isfinite(grid.mean) & (grid.count > 0))
    layers = [np.where(empty, BAG_NODATA, grid.mean), np.where(empty, BAG_NODATA, grid.std)]
    options = {"VAR_VERTICAL_UNCERT_CODE": "rawStdDev",
               "VAR_VERT_WKT": up.crs(crs).sub_crs_list[1].to_wkt(version="WKT1_GDAL"),
               "VAR_ABSTRACT": "bathyslam depth grid after loop closure; uncertainty: standard "
                               "deviation of the cell's soundings (not a TPU model)",
               "VAR_PROCESS_STEP_DESCRIPTION": "gridded by bathyslam from loop-closure "
                                               "corrected soundings (cell mean)"}
    data = GDALDataFinder().search()  # named: GDAL_DATA is not set on a writer's side thread
    if data and (Path(data) / "bag_template.xml").is_file():
        options["TEMPLATE"] = str(Path(data) / "bag_template.xml")
    with atomic_path(path) as tmp, _whole(path):
        with rasterio.open(tmp, "w", driver="BAG", height=rows, width=cols, count=2,
                           dtype="float32", nodata=BAG_NODATA, crs=crs,
                           transform=from_origin(grid.west, grid.north, *grid.cell),
                           **options) as dst:
            dst.write(np.stack(layers).astype(np.float32))
        _read_back(tmp)
    return path


def write_laz(path: Path, world: np.ndarray, *, origin: tuple[float, float], crs: str | None,
              vertical: Vertical, fields: SoundingFields) -> Path:
    """LAS 1.4 point format 6, LAZ-compressed: coordinates in the CRS (millimetres, or 1e-8
    degree for a geographic one), z in the `vertical` convention, class 40 (bathymetry), the
    withheld bit on the soundings the file flagged, GPS time (adjusted standard GPS time, with
    the date's leap seconds, when the pings carry POSIX stamps), the survey line as point
    source (0 = in a turn), and the ping, line file, beam and withheld reason as extra
    dimensions."""
    import laspy

    geographic = crs is not None and _is_geographic(crs)
    header = laspy.LasHeader(point_format=6, version="1.4")
    header.add_extra_dims([
        laspy.ExtraBytesParams(name="ping", type=np.uint32, description="ping index"),
        laspy.ExtraBytesParams(name="file", type=np.uint16,
                               description="line file (report survey.files)"),
        laspy.ExtraBytesParams(name="beam", type=np.int16, description="beam number (-1: none)"),
        laspy.ExtraBytesParams(name="withheld_reason", type=np.uint8,
                               description="0 kept,1 flag,2 reject,3 depth")])
    xy_scale = 1e-8 if geographic else 0.001
    header.scales = np.array([xy_scale, xy_scale, 0.001])
    first = world[0, :2] if len(world) else np.zeros(2)
    header.offsets = np.array([np.floor(origin[0] + first[0]), np.floor(origin[1] + first[1]), 0.0])
    header.system_identifier = "bathyslam"
    if crs is not None:
        header.add_crs(vertical.crs(crs))
    posix = is_posix(fields.time_s)
    if posix:
        header.global_encoding.gps_time_type = laspy.header.GpsTimeType.STANDARD
    try:
        with atomic_path(path) as tmp, laspy.open(str(tmp), mode="w", header=header) as writer:
            _write_points(writer, header, world, origin, vertical, fields, posix)
    except OSError:
        raise
    except Exception as err:  # lazrs raises its own error type on a failed write
        raise BathyslamError(f"{path}: could not be written ({type(err).__name__}: "
                             f"{' '.join(str(err).split())[:200]})") from None
    return path


def _write_points(writer, header, world: np.ndarray, origin: tuple[float, float],
                  vertical: Vertical, fields: SoundingFields, posix: bool) -> None:
    import laspy

    for lo in range(0, len(world), CHUNK):  # in chunks: the whole survey at once took 1.8 GB
        hi = min(lo + CHUNK, len(world))
        points = laspy.ScaleAwarePointRecord.zeros(hi - lo, header=header)
        points.x, points.y = world[lo:hi, 0] + origin[0], world[lo:hi, 1] + origin[1]
        points.z = vertical.z(world[lo:hi, 2])
        points.classification = np.full(hi - lo, BATHYMETRY_CLASS, np.uint8)
        t = fields.time_s[lo:hi]
        points.gps_time = adjusted_gps_time(t) if posix else t
        points.point_source_id = np.clip(fields.line[lo:hi] + 1, 0, 65535).astype(np.uint16)
        points.ping = fields.ping[lo:hi]
        points.file = np.clip(fields.file[lo:hi], 0, 65535).astype(np.uint16)
        points.beam = np.clip(fields.beam[lo:hi], -1, 32767).astype(np.int16)
        reason = fields.withheld[lo:hi]
        points.withheld = (reason > 0).astype(np.uint8)
        points.withheld_reason = reason
        writer.write_points(points)


def _is_geographic(crs: str) -> bool:
    from pyproj import CRS

    return CRS.from_user_input(crs).is_geographic


def vertical_of(survey, convention: str) -> Vertical:
    """The vertical convention a run's products use, with the survey's vertical reference."""
    return Vertical(convention, str(survey.meta.get("vertical_reference", "unknown")))


def write_products(path_of: Callable[[str], Path], survey, name: str, points: np.ndarray,
                   fields: SoundingFields, *, grid_cell_m: float, vertical: Vertical,
                   laz: bool = False, bag: bool = False) -> list[str]:
    """map_<name>.tif of the soundings, with `bag` map_<name>.bag of the same grid (for a
    survey with a CRS) and with `laz` soundings_<name>.laz of every point (`mapping.placed`,
    withheld ones flagged) of one map of a run, each at `path_of(file)`; returns the files
    written."""
    crs, origin = survey.meta.get("crs"), tuple(survey.meta.get("origin_m", (0.0, 0.0)))
    files = [f"map_{name}.tif"]
    grid = grid_depth(points[fields.withheld == 0], grid_cell_m, origin)
    write_geotiff(path_of(files[0]), grid, crs, vertical)
    if bag and crs is not None:  # a BAG has to be on the Earth
        files.append(f"map_{name}.bag")
        write_bag(path_of(files[-1]), grid, crs, vertical)
    if laz:
        files.append(f"soundings_{name}.laz")
        write_laz(path_of(files[-1]), points, origin=origin, crs=crs, vertical=vertical,
                  fields=fields)
    return files


def products_entry(survey, grid_cell_m: float, vertical: Vertical, files: list[str]) -> dict:
    """report.json's account of the products: which files, in which CRS, at what cell size,
    with z in which convention from which reference."""
    return {"crs": survey.meta.get("crs"),
            "origin_m": list(survey.meta.get("origin_m", (0.0, 0.0))),
            "grid_cell_m": grid_cell_m, "vertical": vertical.convention,
            "vertical_reference": vertical.reference, "files": files}


def export_run(run_dir: Path, crs: str | None = None, cell_m: float | None = None) -> dict:
    """Write a run's GeoTIFFs, BAG and LAZ again from its PLY maps and report.json, in its CRS
    or reprojected to `crs` (projected, or geographic: cells of `cell_m` on the ground in
    degrees), at its cell or `cell_m`. Every file and report.json's account of the products
    is written first and all are swapped in together: a failure leaves the run as it was."""
    run_dir = Path(run_dir)
    require_complete(run_dir, verify=True)  # it reads only what the run wrote
    with FolderLock(run_dir):
        out = _export(run_dir, crs, cell_m)
        record_files(run_dir, [*out["files"], "report.json"])
    return out


def _export(run_dir: Path, crs: str | None, cell_m: float | None) -> dict:
    from bathyslam.crs import parse_crs, reproject
    from bathyslam.io.ply import read_ply
    from bathyslam.mapping import SoundingFields

    try:
        report = json.loads((run_dir / "report.json").read_text())
        products = report["stages"]["mapping"]["products"]
        products["files"], products["grid_cell_m"]
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        raise BathyslamError(f"{run_dir}: not a finished bathyslam run (no report.json with "
                             "mapping products)") from None
    survey = report.get("survey", {})  # the PLY maps' frame: the survey's CRS and origin
    src, origin = survey.get("crs", products["crs"]), tuple(survey.get("origin_m",
                                                                       products["origin_m"]))
    vertical = Vertical(products.get("vertical", "depth"),
                        products.get("vertical_reference", "unknown"))
    # a run in its own frame has metres: --crs can only name a projected CRS for them
    dst = parse_crs(crs, projected=src is None, what="--crs") if crs else src
    maps = {}
    for name in ("map_before", "map_after"):
        if not (run_dir / f"{name}.ply").exists():
            raise BathyslamError(f"{run_dir / (name + '.ply')}: missing (the run had "
                                 "mapping.write_ply: false)")
        maps[name] = read_ply(run_dir / f"{name}.ply")
        bad = ~(np.isfinite(maps[name]["x"]) & np.isfinite(maps[name]["y"])
                & np.isfinite(maps[name]["z"]))
        if bad.any():
            raise BathyslamError(f"{run_dir / (name + '.ply')}: {int(bad.sum())} vertices are "
                                 f"not finite (the first is vertex {int(np.argmax(bad))})")
    first = maps["map_after"]
    cell = cell_m or products["grid_cell_m"]
    grid_cell: float | tuple[float, float] = cell
    if src is not None and dst != src:
        for v in maps.values():
            v["x"], v["y"] = reproject(v["x"] + origin[0], v["y"] + origin[1], src, dst)
        if _is_geographic(dst):
            origin = (0.0, 0.0)
            grid_cell = _degrees_of(cell, float(np.median(first["y"])))
        else:
            origin = (float(np.round(first["x"][0])), float(np.round(first["y"][0])))
            for v in maps.values():
                v["x"], v["y"] = v["x"] - origin[0], v["y"] - origin[1]
    out = {"crs": dst, "origin_m": list(origin), "grid_cell_m": cell,
           "grid_cell": list(np.broadcast_to(grid_cell, 2).astype(float)),
           "vertical": vertical.convention, "vertical_reference": vertical.reference,
           "files": []}
    staging = Path(tempfile.mkdtemp(prefix=".export-", dir=run_dir))
    try:  # every file into a staging folder first, all moved in once each is whole
        def staged(name: str) -> Path:
            out["files"].append(name)
            return staging / name

        for name, v in maps.items():
            kept = v["withheld"] == 0 if "withheld" in v else slice(None)
            grid = grid_depth(np.column_stack([v["x"], v["y"], v["z"]])[kept], grid_cell, origin)
            write_geotiff(staged(f"{name}.tif"), grid, dst, vertical)
            if name == "map_after" and "map_after.bag" in products["files"] and dst:
                write_bag(staged("map_after.bag"), grid, dst, vertical)
        n = len(first["x"])  # PLY maps of earlier releases lack the newer fields
        fields = SoundingFields(ping=first["ping"], line=first["line"], time_s=first["time"],
                                file=first.get("file", np.zeros(n, np.int32)),
                                beam=first.get("beam", np.full(n, -1, np.int32)),
                                withheld=first.get("withheld", np.zeros(n, np.uint8)))
        write_laz(staged("soundings_after.laz"), np.column_stack([first["x"], first["y"],
                                                                  first["z"]]),
                  origin=origin, crs=dst, vertical=vertical, fields=fields)
        others = [f for f in products["files"] if f not in out["files"]]  # track, CSV: WGS84
        report["stages"]["mapping"]["products"] = {**out, "files": [*out["files"], *others]}
        write_json(staging / "report.json", report)
        for name in [*out["files"], "report.json"]:
            os.replace(staging / name, run_dir / name)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return out


def _degrees_of(cell_m: float, lat_deg: float) -> tuple[float, float]:
    """(longitude, latitude) degrees spanning `cell_m` on the WGS84 ellipsoid at a latitude."""
    from pyproj import Geod

    geod = Geod(ellps="WGS84")
    east, _, _ = geod.fwd(0.0, lat_deg, 90.0, cell_m)
    _, north, _ = geod.fwd(0.0, lat_deg, 0.0, cell_m)
    return float(east), float(north - lat_deg)

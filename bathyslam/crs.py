"""Coordinate reference systems: geographic fixes projected to a metric CRS, and the survey's
local frame (projected minus an origin) that every stage works in.

Float32 consumers (rerun, LAZ scales) lose nothing in the local frame; the CRS and the origin
travel in the survey's meta (`crs`, `origin_m`, `origin_wgs84`) into report.json and every
georeferenced product, which adds the origin back.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from bathyslam.errors import BathyslamError


def utm_epsg(lat_deg: float, lon_deg: float) -> int:
    """EPSG code of the WGS84 UTM zone holding a position (326xx north, 327xx south)."""
    zone = int(np.floor((lon_deg + 180.0) / 6.0)) % 60 + 1
    return (32600 if lat_deg >= 0 else 32700) + zone


def parse_crs(crs: str, *, projected: bool = True, what: str = "dataset.crs") -> str:
    """'EPSG:32631' from 'EPSG:32631', 'epsg:32631' or '32631'; raises one line otherwise, and
    for a geographic CRS where a `projected` (metric) one is needed."""
    from pyproj import CRS
    from pyproj.exceptions import CRSError

    text = crs.strip()
    try:
        parsed = CRS.from_user_input(int(text) if text.isdigit() else text)
    except CRSError:
        raise BathyslamError(f"{what}: {crs!r} is not a CRS pyproj knows") from None
    if parsed.is_compound:
        horizontal = parsed.sub_crs_list[0].to_epsg()
        raise BathyslamError(f"{what}: {crs!r} is a compound CRS; give its horizontal part"
                             + (f" (EPSG:{horizontal})" if horizontal else ""))
    code = parsed.to_epsg()
    if code is None:
        raise BathyslamError(f"{what}: {crs!r} has no EPSG code")
    if projected and parsed.is_geographic:
        raise BathyslamError(f"{what}: {crs!r} is geographic; give a projected (metric) CRS")
    return f"EPSG:{code}"


@dataclass(frozen=True)
class Georef:
    """A projected CRS and the origin of the local frame in it (metres, easting/northing)."""

    crs: str
    origin_m: tuple[float, float]

    @classmethod
    def for_fixes(cls, lat_deg: np.ndarray, lon_deg: np.ndarray, crs: str = "auto") -> Georef:
        """The configured CRS (or the UTM zone of the first fix) with the origin at the first
        fix, rounded to the metre."""
        lat0, lon0 = float(lat_deg[0]), float(lon_deg[0])
        if not (-90 <= lat0 <= 90 and -180 <= lon0 <= 360):
            raise BathyslamError(f"first position lat {lat0}, lon {lon0} is not on the Earth")
        code = f"EPSG:{utm_epsg(lat0, lon0)}" if crs == "auto" else parse_crs(crs)
        e, n = _transformer("EPSG:4326", code).transform(lon0, lat0)
        return cls(code, (float(np.round(e)), float(np.round(n))))

    def project(self, lat_deg: np.ndarray, lon_deg: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Local x (east) and y (north) in metres of geographic WGS84 positions."""
        e, n = _transformer("EPSG:4326", self.crs).transform(lon_deg, lat_deg)
        return np.asarray(e) - self.origin_m[0], np.asarray(n) - self.origin_m[1]

    def to_wgs84(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(lat_deg, lon_deg) of local positions."""
        lon, lat = _transformer(self.crs, "EPSG:4326").transform(
            np.asarray(x) + self.origin_m[0], np.asarray(y) + self.origin_m[1])
        return np.asarray(lat), np.asarray(lon)

    def grid_factors(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Grid convergence (deg; a grid bearing is the true bearing minus it) and point
        scale (projected metres per metre on the ellipsoid) at local positions, from PROJ.

        A vendor heading is a true heading and a beam's offset a length on the ground: on a
        UTM grid 3 km from nadir they would land 20 m off (0.4 deg) and 4 m off (scale 1.0014)
        without these."""
        lat, lon = self.to_wgs84(x, y)
        f = _proj(self.crs).get_factors(np.atleast_1d(lon), np.atleast_1d(lat))
        return (np.asarray(f.meridian_convergence, dtype=np.float64).reshape(np.shape(lat)),
                np.sqrt(np.asarray(f.areal_scale, dtype=np.float64)).reshape(np.shape(lat)))

    def meta(self, first_xy: tuple[float, float]) -> dict:
        """The survey-meta entries: CRS, origin, and the WGS84 position of `first_xy` (local)."""
        lat, lon = self.to_wgs84(float(first_xy[0]), float(first_xy[1]))
        return {"crs": self.crs, "origin_m": list(self.origin_m),
                "origin_wgs84": {"lat_deg": float(lat), "lon_deg": float(lon)}}


AREA_MARGIN_DEG = 1.0  # a survey may run a little past its CRS's stated area of use


def check_covers(code: str, lat: float, lon: float) -> None:
    """One line when a configured CRS is not meant for where the survey is (EPSG:3031, the
    Antarctic polar stereographic, for data off Belgium)."""
    from pyproj import CRS

    crs = CRS.from_user_input(code)
    area = crs.area_of_use
    if area is None:
        return
    lon = (lon + 180.0) % 360.0 - 180.0
    inside_lon = (area.west - AREA_MARGIN_DEG <= lon <= area.east + AREA_MARGIN_DEG
                  if area.west <= area.east else lon >= area.west - AREA_MARGIN_DEG
                  or lon <= area.east + AREA_MARGIN_DEG)  # an area across the antimeridian
    if not (area.south - AREA_MARGIN_DEG <= lat <= area.north + AREA_MARGIN_DEG and inside_lon):
        raise BathyslamError(f"dataset.crs: {code} ({crs.name}) is for lat {area.south:g}.."
                             f"{area.north:g}, lon {area.west:g}..{area.east:g}; the survey's "
                             f"first fix is at lat {lat:.4f}, lon {lon:.4f}")


def reproject(x: np.ndarray, y: np.ndarray, src: str, dst: str) -> tuple[np.ndarray, np.ndarray]:
    """Projected coordinates from one CRS to another."""
    a, b = _transformer(src, dst).transform(x, y)
    return np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)


@functools.lru_cache(maxsize=16)
def _proj(crs: str):
    """A (cached) pyproj projection, for its scale and convergence factors."""
    from pyproj import Proj

    return Proj(crs)


@functools.lru_cache(maxsize=16)
def _transformer(src: str, dst: str):
    """A (cached: pyproj takes ~10 ms to build one) transformer between two CRSs."""
    from pyproj import Transformer

    return _Arrays(Transformer.from_crs(src, dst, always_xy=True))


class _Arrays:
    """A pyproj transformer that takes arrays of any size: pyproj sends one-element arrays
    down its scalar path, which numpy >= 1.25 warns about."""

    def __init__(self, transformer) -> None:
        self._t = transformer

    def transform(self, x, y):
        if np.ndim(x) == 0:
            return self._t.transform(float(x), float(y))
        x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
        if x.size == 1:
            a, b = self._t.transform(float(x.reshape(-1)[0]), float(y.reshape(-1)[0]))
            return np.full(x.shape, a), np.full(y.shape, b)
        return self._t.transform(x, y)

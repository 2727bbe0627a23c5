"""Synthetic seabed: spectral (fractal) relief plus features that differ from place to place.

The height field lives on a regular grid and is evaluated with a cubic B-spline
(`Terrain.height`), so it is smooth between nodes and the MBES ray caster can solve for the
exact intersection. Features (ridges, mounds, pockmarks/scours, sediment patches of other
roughness, boulder fields, ripple fields of varying wavelength and direction) are placed at
random so that no two places look alike, which is what a place-recognition test needs.
Glacial lineations, iceberg ploughmarks and fault scarps give long linear structures (the
`glacial` preset); a real seabed grid (`grid_path`, a BAG) can replace the fractal base.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from bathyslam.config import TerrainConfig


@dataclass(frozen=True)
class Terrain:
    """A height field z = h(x, y) (ENU, metres) on a grid with origin (x0, y0)."""

    x0: float
    y0: float
    resolution_m: float
    heights: np.ndarray  # (ny, nx) node heights
    coeffs: np.ndarray  # (ny, nx) cubic B-spline coefficients of `heights`
    measured: np.ndarray | None = None  # (ny, nx) bool: a real grid's own data (None: all)

    def covers(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Whether world x, y lie on nodes of real data (always, for a simulated seabed)."""
        if self.measured is None:
            return np.ones(np.shape(x), dtype=bool)
        i = np.round((np.asarray(x) - self.x0) / self.resolution_m).astype(np.int64)
        j = np.round((np.asarray(y) - self.y0) / self.resolution_m).astype(np.int64)
        ny, nx = self.measured.shape
        inside = (i >= 0) & (i < nx) & (j >= 0) & (j < ny)
        out = np.zeros(np.shape(x), dtype=bool)
        out[inside] = self.measured[j[inside], i[inside]]
        return out

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Seabed height at world x, y (any shape), cubic spline between nodes."""
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        coords = np.stack([(y.ravel() - self.y0) / self.resolution_m,
                           (x.ravel() - self.x0) / self.resolution_m])
        z = ndimage.map_coordinates(self.coeffs, coords, order=3, prefilter=False, mode="mirror")
        return z.reshape(x.shape)

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """(xmin, xmax, ymin, ymax) covered by the grid."""
        ny, nx = self.heights.shape
        r = self.resolution_m
        return self.x0, self.x0 + (nx - 1) * r, self.y0, self.y0 + (ny - 1) * r


def fractal_field(shape: tuple[int, int], resolution_m: float, beta: float,
                  max_wavelength_m: float, rng: np.random.Generator,
                  split_wavelength_m: float | None = None):
    """Zero-mean Gaussian field with power spectrum ~ (k^2 + k0^2)^(-beta/2), unit std.

    With `split_wavelength_m`, returns (long, short): the parts with wavelengths above and
    below the split, which sum to the unit-std field.
    """
    ny, nx = shape
    ky = np.fft.fftfreq(ny, d=resolution_m)[:, None]
    kx = np.fft.rfftfreq(nx, d=resolution_m)[None, :]
    k2 = kx**2 + ky**2
    amplitude = (k2 + (1.0 / max_wavelength_m) ** 2) ** (-beta / 4.0)
    amplitude[0, 0] = 0.0
    spectrum = amplitude * (rng.standard_normal(amplitude.shape)
                            + 1j * rng.standard_normal(amplitude.shape))
    field = np.fft.irfft2(spectrum, s=shape)
    norm = field.std() + 1e-300
    if split_wavelength_m is None:
        return field / norm
    long = np.fft.irfft2(np.where(k2 < split_wavelength_m**-2, spectrum, 0), s=shape) / norm
    return long, field / norm - long


class _Canvas:
    """Adds localised shapes into a height grid, touching only each shape's bounding box."""

    def __init__(self, heights: np.ndarray, x0: float, y0: float, res: float):
        self.h, self.x0, self.y0, self.res = heights, x0, y0, res

    def local(self, cx: float, cy: float, reach: float):
        """Grid window around (cx, cy): (slice_y, slice_x, dx, dy) with dx, dy relative."""
        ny, nx = self.h.shape
        i0 = max(int((cx - reach - self.x0) / self.res), 0)
        i1 = min(int((cx + reach - self.x0) / self.res) + 2, nx)
        j0 = max(int((cy - reach - self.y0) / self.res), 0)
        j1 = min(int((cy + reach - self.y0) / self.res) + 2, ny)
        if i0 >= i1 or j0 >= j1:
            return None
        xs = self.x0 + np.arange(i0, i1) * self.res - cx
        ys = self.y0 + np.arange(j0, j1) * self.res - cy
        return slice(j0, j1), slice(i0, i1), xs[None, :], ys[:, None]

    def add(self, cx: float, cy: float, reach: float, shape_fn) -> None:
        win = self.local(cx, cy, reach)
        if win is not None:
            sy, sx, dx, dy = win
            self.h[sy, sx] += shape_fn(dx, dy)


def _rotated(dx: np.ndarray, dy: np.ndarray, angle: float) -> tuple[np.ndarray, np.ndarray]:
    c, s = np.cos(angle), np.sin(angle)
    return c * dx + s * dy, -s * dx + c * dy


def _blob_mask(u: np.ndarray, v: np.ndarray, radius: float, aspect: float) -> np.ndarray:
    """Soft-edged ellipse (super-Gaussian), 1 inside, 0 well outside."""
    r2 = (u / radius) ** 2 + (v * aspect / radius) ** 2
    return np.exp(-(r2**2))


def make_terrain(cfg: TerrainConfig, bounds: tuple[float, float, float, float],
                 rng: np.random.Generator) -> Terrain:
    """Build the seabed covering `bounds` = (xmin, xmax, ymin, ymax) plus the margin."""
    res = cfg.resolution_m
    xmin, xmax, ymin, ymax = bounds
    x0, y0 = xmin - cfg.margin_m, ymin - cfg.margin_m
    nx = int(np.ceil((xmax + cfg.margin_m - x0) / res)) + 1
    ny = int(np.ceil((ymax + cfg.margin_m - y0) / res)) + 1
    area = (x0, x0 + (nx - 1) * res, y0, y0 + (ny - 1) * res)

    def uniform(r: tuple[float, float], n: int | None = None):
        return rng.uniform(r[0], r[1], n)

    def count(per_km2: float) -> int:
        return int(rng.poisson(per_km2 * (area[1] - area[0]) * (area[3] - area[2]) / 1e6))

    def centre(n: int):
        return rng.uniform(area[0], area[1], n), rng.uniform(area[2], area[3], n)

    measured = None
    if cfg.grid_path is not None:  # a real seabed, centred on the route
        h, measured, x0, y0 = _real_seabed(cfg, bounds)
        ny, nx = h.shape
        area = (x0, x0 + (nx - 1) * res, y0, y0 + (ny - 1) * res)
    else:
        h = _fractal_base(cfg, (x0, y0, nx, ny), area, rng)
    canvas = _Canvas(h, x0, y0, res)

    # sediment patches: fine relief whose strength changes from patch to patch
    rough = fractal_field((ny, nx), res, 2.6, 12.0 * max(res, 0.5) * 4, rng)
    strength = np.full((ny, nx), cfg.patch_roughness_m[0] * 0.3)
    patches = _Canvas(strength, x0, y0, res)
    for cx, cy in zip(*centre(count(cfg.roughness_patches_per_km2))):
        radius, aspect, angle = uniform(cfg.patch_radius_m), rng.uniform(1, 2.5), rng.uniform(0,
                                                                                              np.pi)
        amp = uniform(cfg.patch_roughness_m)
        patches.add(cx, cy, 1.6 * radius * aspect,
                    lambda dx, dy, r=radius, a=aspect, t=angle, s=amp:
                    s * _blob_mask(*_rotated(dx, dy, t), r, a))
    h += strength * rough
    del rough, strength

    # ridges: long, curved, tapered at both ends
    for cx, cy in zip(*centre(count(cfg.ridges_per_km2))):
        length, width = uniform(cfg.ridge_length_m), uniform(cfg.ridge_width_m)
        height, angle, bend = uniform(cfg.ridge_height_m), rng.uniform(0, np.pi), rng.normal(0, 0.4)

        def ridge(dx, dy, L=length, w=width, a=height, t=angle, k=bend):
            u, v = _rotated(dx, dy, t)
            v = v - k * u**2 / L
            taper = np.clip(1.0 - (2.0 * u / L) ** 2, 0.0, None) ** 1.5
            return a * taper * np.exp(-((v / w) ** 2))

        canvas.add(cx, cy, 0.6 * length + 3 * width, ridge)

    # mounds (positive) and pockmarks/scours (negative, scours elongated, with a rim)
    for cx, cy in zip(*centre(count(cfg.mounds_per_km2))):
        radius, height, aspect, angle = (uniform(cfg.mound_radius_m), uniform(cfg.mound_height_m),
                                         rng.uniform(1, 1.8), rng.uniform(0, np.pi))

        def mound(dx, dy, r=radius, a=height, e=aspect, t=angle):
            u, v = _rotated(dx, dy, t)
            return a * np.exp(-((u / (r * e)) ** 2 + (v / r) ** 2))

        canvas.add(cx, cy, 3 * radius * aspect, mound)
    for cx, cy in zip(*centre(count(cfg.pockmarks_per_km2))):
        radius, depth, aspect, angle = (uniform(cfg.pockmark_radius_m),
                                        uniform(cfg.pockmark_depth_m),
                                        rng.choice([1.0, rng.uniform(2, 4)]), rng.uniform(0, np.pi))

        def pockmark(dx, dy, r=radius, a=depth, e=aspect, t=angle):
            u, v = _rotated(dx, dy, t)
            q = (u / (r * e)) ** 2 + (v / r) ** 2
            return -a * (1.0 - 0.6 * q) * np.exp(-q)

        canvas.add(cx, cy, 3.5 * radius * aspect, pockmark)

    # boulder fields: clusters of small, steep bumps
    for fx, fy in zip(*centre(count(cfg.boulder_fields_per_km2))):
        field_r = uniform(cfg.boulder_field_radius_m)
        n = cfg.boulders_per_field
        rr = field_r * np.sqrt(rng.uniform(0, 1, n))
        th = rng.uniform(0, 2 * np.pi, n)
        for bx, by, radius, height in zip(fx + rr * np.cos(th), fy + rr * np.sin(th),
                                          uniform(cfg.boulder_radius_m, n),
                                          uniform(cfg.boulder_height_m, n)):
            canvas.add(bx, by, 2.5 * radius,
                       lambda dx, dy, r=radius,
                       a=height: a * np.exp(-((dx**2 + dy**2) / r**2) ** 1.5))

    # ripple fields: each with its own wavelength, direction, sinuosity and asymmetry
    for cx, cy in zip(*centre(count(cfg.ripple_fields_per_km2))):
        radius, wavelength = uniform(cfg.ripple_field_radius_m), uniform(cfg.ripple_wavelength_m)
        height, angle = uniform(cfg.ripple_height_m), rng.uniform(0, np.pi)
        aspect, phase0 = rng.uniform(1, 2), rng.uniform(0, 2 * np.pi)
        sinuosity = rng.uniform(0, 1.5)

        def ripples(dx, dy, r=radius, lam=wavelength, a=height, t=angle, e=aspect, p=phase0,
                    sn=sinuosity):
            u, v = _rotated(dx, dy, t)
            phase = 2 * np.pi * u / lam + sn * np.sin(2 * np.pi * v / (6 * lam)) + p
            profile = np.sin(phase) + 0.25 * np.sin(2 * phase)
            return 0.5 * a * profile * _blob_mask(u, v, r, e)

        canvas.add(cx, cy, 1.6 * radius * 2, ripples)

    _glacial_and_tectonic(cfg, canvas, count, centre, uniform, rng)
    np.clip(h, cfg.depth_limits_m[0], cfg.depth_limits_m[1], out=h)
    coeffs = ndimage.spline_filter(h, order=3, mode="mirror")
    return Terrain(x0=x0, y0=y0, resolution_m=res, heights=h, coeffs=coeffs, measured=measured)


def _fractal_base(cfg: TerrainConfig, grid: tuple[float, float, int, int],
                  area: tuple[float, float, float, float], rng: np.random.Generator) -> np.ndarray:
    """Regional plane plus fractal relief on the (x0, y0, nx, ny) grid."""
    x0, y0, nx, ny = grid
    res = cfg.resolution_m
    slope_dir = rng.uniform(0, 2 * np.pi)
    gx = (x0 + np.arange(nx) * res - 0.5 * (area[0] + area[1]))[None, :]
    gy = (y0 + np.arange(ny) * res - 0.5 * (area[2] + area[3]))[:, None]
    h = cfg.base_depth_m + cfg.regional_slope * (np.cos(slope_dir) * gx + np.sin(slope_dir) * gy)
    # the shorter wavelengths' amplitude varies by region (log-normal), so rugged and smooth
    # areas alternate while the regional depth stays in range
    split = 2.0 * cfg.patch_radius_m[1]
    modulation = np.exp(cfg.fractal_contrast * fractal_field((ny, nx), res, 4.0, split, rng))
    long, short = fractal_field((ny, nx), res, cfg.fractal_beta, cfg.fractal_max_wavelength_m,
                                rng, split_wavelength_m=split)
    return h + cfg.fractal_std_m * (long + modulation * short)


def _real_seabed(cfg: TerrainConfig, bounds: tuple[float, float, float, float]
                 ) -> tuple[np.ndarray, np.ndarray, float, float]:
    """The grid of `cfg.grid_path` at `resolution_m`, its empty nodes filled from the nearest
    measured one, placed so the centroid of its data sits at the centre of `bounds`.
    Returns heights, the measured-node mask and the grid origin (x0, y0)."""
    from bathyslam.io.bag import read_bag

    grid = read_bag(cfg.grid_path)
    z = grid.heights
    empty = np.isnan(z)
    nearest = ndimage.distance_transform_edt(empty, return_distances=False, return_indices=True)
    z = z[tuple(nearest)]
    scale = grid.resolution_m / cfg.resolution_m
    if scale != 1.0:  # resample the filled grid and its mask at the configured spacing
        shape = tuple(int((n - 1) * scale) + 1 for n in z.shape)
        coords = np.stack(np.meshgrid(*(np.arange(n) / scale for n in shape), indexing="ij"))
        z = ndimage.map_coordinates(z, coords, order=3, mode="nearest")
        empty = ndimage.map_coordinates(empty.astype(float), coords, order=0) > 0.5
    jj, ii = np.nonzero(~empty)
    x0 = 0.5 * (bounds[0] + bounds[1]) - ii.mean() * cfg.resolution_m
    y0 = 0.5 * (bounds[2] + bounds[3]) - jj.mean() * cfg.resolution_m
    return z, ~empty, x0, y0


def _glacial_and_tectonic(cfg: TerrainConfig, canvas: _Canvas, count, centre, uniform,
                          rng: np.random.Generator) -> None:
    """Lineations along the ice flow, ploughmarks in any direction, fault scarps."""
    flow = np.radians(cfg.lineation_direction_deg)
    for cx, cy in zip(*centre(count(cfg.lineations_per_km2))):
        length, width = uniform(cfg.lineation_length_m), uniform(cfg.lineation_width_m)
        height, angle = uniform(cfg.lineation_height_m), flow + rng.normal(0, np.radians(
            cfg.lineation_spread_deg))

        def lineation(dx, dy, L=length, w=width, a=height, t=angle):
            u, v = _rotated(dx, dy, t)
            taper = np.clip(1.0 - (2.0 * u / L) ** 2, 0.0, None) ** 0.5
            return a * taper * np.exp(-((v / w) ** 2))

        canvas.add(cx, cy, 0.55 * length + 3 * width, lineation)
    for cx, cy in zip(*centre(count(cfg.ploughmarks_per_km2))):
        length, width = uniform(cfg.ploughmark_length_m), uniform(cfg.ploughmark_width_m)
        depth, angle = uniform(cfg.ploughmark_depth_m), rng.uniform(0, np.pi)
        wander, wavelength = rng.uniform(0.5, 3.0) * width, rng.uniform(0.3, 1.0) * length

        def ploughmark(dx, dy, L=length, w=width, a=depth, t=angle, s=wander, lam=wavelength):
            u, v = _rotated(dx, dy, t)
            v = np.abs(v - s * np.sin(2 * np.pi * u / lam))
            taper = np.clip(1.0 - (2.0 * u / L) ** 2, 0.0, None) ** 0.5
            furrow = -np.exp(-((v / (0.5 * w)) ** 2))
            berms = 0.35 * np.exp(-(((v - 0.9 * w) / (0.35 * w)) ** 2))
            return a * taper * (furrow + berms)

        canvas.add(cx, cy, 0.55 * length + 2 * width + wander, ploughmark)
    for cx, cy in zip(*centre(count(cfg.scarps_per_km2))):
        length, height, angle = uniform(cfg.scarp_length_m), uniform(cfg.scarp_height_m), \
            rng.uniform(0, np.pi)
        width = rng.uniform(0.005, 0.02) * length  # the slope of the scarp face

        def scarp(dx, dy, L=length, a=height, t=angle, w=width):
            u, v = _rotated(dx, dy, t)
            taper = np.clip(1.0 - (2.0 * u / L) ** 2, 0.0, None)
            return 0.5 * a * taper * np.tanh(v / w) * np.exp(-((v / (0.25 * L)) ** 2))

        canvas.add(cx, cy, 0.6 * length, scarp)

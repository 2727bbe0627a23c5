"""The scales a survey's own geometry asks for, where the config says "auto": the submap crop
d and the keyframe spacing (the paper's two regimes), and the product grid's cell (NOAA's
resolution by depth, coarsened until the soundings fill it).

Measured on the vehicle-frame soundings and the provided navigation, so no pose estimate is
needed: the range below the sonar (water depth for a ship, altitude for an AUV: what sets
the footprint), the swath width, and the soundings' plan density (swath width times the
spacing of the pings, over the beams of a ping).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from bathyslam.config import BathySlamConfig
from bathyslam.survey import Survey

SHALLOW_BELOW_M = 30.0  # the paper's rivers and lakes (3-15 m) against its deep sea (>= 50 m)
SHALLOW_D_M, DEEP_D_M = 10.0, 100.0  # the paper's d in each regime
NOAA_FIRST_M = 20.0  # NOAA HSSD: 1 m cells to 20 m depth, 2 m to 40 m, ... doubling
FILL_SPACINGS = 1.5  # a cell spans at least this many sounding spacings: no dotted grids
SAMPLE_PINGS = 2000  # pings measured (evenly spread): the medians settle long before


@dataclass(frozen=True)
class SwathGeometry:
    """Medians over the pings of a survey (m)."""

    depth_m: float  # range below the sonar
    swath_m: float  # across-track width of a ping's soundings
    across_m: float  # between neighbouring beams of a ping
    along_m: float  # between consecutive pings (nan without provided navigation)
    beams: float  # soundings per ping

    @classmethod
    def of(cls, survey: Survey) -> SwathGeometry:
        pings = np.unique(np.linspace(0, survey.n_pings - 1, min(SAMPLE_PINGS, survey.n_pings))
                          .astype(np.int64))
        depth, swath, across, beams = [], [], [], []
        for k in pings:
            v = survey.ping_soundings(int(k))
            if len(v) < 2:
                continue
            depth.append(np.median(-v[:, 2]))
            swath.append(np.ptp(v[:, 1]))
            across.append(np.median(np.hypot(*np.diff(v[:, :2], axis=0).T)))
            beams.append(len(v))
        if not depth:
            return cls(math.nan, math.nan, math.nan, math.nan, math.nan)
        along = math.nan
        if survey.provided_poses is not None and survey.n_pings > 1:
            along = float(np.median(np.hypot(*np.diff(survey.provided_poses[:, :2, 3], axis=0).T)))
        return cls(float(np.median(depth)), float(np.median(swath)), float(np.median(across)),
                   along, float(np.median(beams)))

    @property
    def spacing_m(self) -> float:
        """The soundings' plan spacing were they spread evenly over the swath (the square
        root of the area per sounding); the beams' own spacing without the pings' one."""
        if np.isfinite(self.along_m) and self.along_m > 0 and self.beams > 0:
            return math.sqrt(self.swath_m * self.along_m / self.beams)
        return self.across_m


def round_125(x: float) -> float:
    """`x` rounded down to 1, 2 or 5 times a power of ten."""
    power = 10.0 ** math.floor(math.log10(x))
    return max(m for m in (1.0, 2.0, 5.0) if m * power <= x) * power


def submap_scales(geometry: SwathGeometry) -> tuple[str, float, float]:
    """(regime, d, keyframe spacing): the paper's shallow d = 10 m below `SHALLOW_BELOW_M`;
    deep, d = 100 m, widened to half the swath (rounded to 1-2-5) for ship surveys kilometres
    deep, whose crops would otherwise hold a handful of soundings; keyframes every d / 2."""
    if not geometry.depth_m >= SHALLOW_BELOW_M:  # also nan: nothing measured
        return "shallow", SHALLOW_D_M, SHALLOW_D_M / 2
    d = max(DEEP_D_M, round_125(geometry.swath_m / 2)) if geometry.swath_m > 0 else DEEP_D_M
    return "deep", d, d / 2


def grid_cell(geometry: SwathGeometry) -> float:
    """NOAA's cell for the depth (1 m to 20 m, doubling with the depth), doubled until it
    spans `FILL_SPACINGS` sounding spacings."""
    depth = geometry.depth_m if np.isfinite(geometry.depth_m) else NOAA_FIRST_M
    cell = 2.0 ** max(0, math.ceil(math.log2(max(depth, 1e-3) / NOAA_FIRST_M)))
    spacing = geometry.spacing_m
    while np.isfinite(spacing) and cell < FILL_SPACINGS * spacing:
        cell *= 2.0
    return cell


def for_survey(config: BathySlamConfig, survey: Survey) -> tuple[BathySlamConfig, str | None]:
    """The config in effect for this survey: its "auto" scales set from the survey's
    geometry and an "auto" format named; with a line saying which scales were chosen and
    why (None when none was "auto")."""
    from bathyslam.io import detect_format, survey_paths

    ds, sub, mapping = config.dataset, config.submaps, config.mapping
    update = {}
    if ds.format == "auto" and ds.path is not None:
        fmt = detect_format(survey_paths(ds.path)[0])
        update["dataset"] = ds.model_copy(update={"format": fmt})
    auto = [sub.crop_half_size_m == "auto", sub.keyframe_spacing_m == "auto",
            mapping.grid_cell_m == "auto"]
    line = None
    if any(auto):
        g = SwathGeometry.of(survey)
        regime, d, spacing = submap_scales(g)
        d = d if auto[0] else sub.crop_half_size_m
        spacing = spacing if auto[1] else sub.keyframe_spacing_m
        cell = grid_cell(g) if auto[2] else mapping.grid_cell_m
        update["submaps"] = sub.model_copy(update={"crop_half_size_m": d,
                                                   "keyframe_spacing_m": spacing})
        update["mapping"] = mapping.model_copy(update={"grid_cell_m": cell})
        chosen = ", ".join(text for text, on in ((f"d = {d:g} m", auto[0]),
                                                 (f"keyframes every {spacing:g} m", auto[1]),
                                                 (f"grid cell {cell:g} m", auto[2])) if on)
        line = (f"survey scales: {g.depth_m:.1f} m below the sonar, swath {g.swath_m:.0f} m, "
                f"soundings {g.spacing_m:.2g} m apart: {regime} ({chosen})")
    out = config.model_copy(update=update)
    out._source = config._source
    return out, line

"""The simulator's schema: terrain, trajectory, MBES, sensors and fixes, each section filled
from its preset (`presets.py`) underneath the values a config gives."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

from pydantic import Field, model_validator

from bathyslam.config.fields import Range, StrictModel
from bathyslam.config.presets import (NAVIGATION_FAMILIES, SENSOR_QUALITY, SURVEY_PRESETS,
                                      deep_merge)


def _with_preset(data: Any, key: str, default: str, presets: dict) -> Any:
    """`data` with the values of its named preset filled in underneath (explicit ones win);
    an unknown preset name is left for validation to report."""
    if isinstance(data, dict) and data.get(key, default) in presets:
        return deep_merge(presets[data.get(key, default)], data)
    return data


class TerrainConfig(StrictModel):
    """Seabed height field: fractal base plus explicit, place-dependent features."""

    resolution_m: float = Field(ge=0.01, description="grid node spacing")
    margin_m: float = Field(ge=0, description="terrain extends this far beyond the track")
    base_depth_m: float = Field(lt=0, description="mean seabed height (negative, z up)")
    depth_limits_m: Range = Field(description="seabed height is clipped to [min, max]")
    regional_slope: float = Field(ge=0, description="gradient of the regional plane (m/m)")
    fractal_std_m: float = Field(ge=0, description="std of the fractal (spectral) relief")
    fractal_beta: float = Field(gt=1, description="power-spectrum exponent, P(k) ~ k^-beta")
    fractal_max_wavelength_m: float = Field(gt=0, description="longest fractal wavelength")
    fractal_contrast: float = Field(
        ge=0, description="log-std of the regional modulation of the relief's amplitude")
    ridges_per_km2: float = Field(ge=0, description="elongated ridges per km^2 (Poisson)")
    ridge_height_m: Range
    ridge_length_m: Range
    ridge_width_m: Range
    mounds_per_km2: float = Field(ge=0, description="rounded mounds per km^2 (Poisson)")
    mound_height_m: Range
    mound_radius_m: Range
    pockmarks_per_km2: float = Field(ge=0, description="pockmarks/scours (depressions) per km^2 "
                                                       "(Poisson)")
    pockmark_depth_m: Range
    pockmark_radius_m: Range
    roughness_patches_per_km2: float = Field(ge=0, description="sediment patches of other "
                                                               "roughness per km^2 (Poisson)")
    patch_radius_m: Range
    patch_roughness_m: Range = Field(description="std of the patch's fine relief")
    boulder_fields_per_km2: float = Field(ge=0, description="boulder fields per km^2 (Poisson)")
    boulders_per_field: int = Field(ge=0)
    boulder_field_radius_m: Range
    boulder_height_m: Range
    boulder_radius_m: Range
    ripple_fields_per_km2: float = Field(ge=0,
                                         description="ripple/sand-wave fields per km^2 (Poisson)")
    ripple_field_radius_m: Range
    ripple_wavelength_m: Range
    ripple_height_m: Range
    # glacial and tectonic relief (presets `glacial`); off (0 per km^2) in the others
    lineations_per_km2: float = Field(
        0.0, ge=0, description="glacial lineations per km^2: long, straight, parallel ridges")
    lineation_direction_deg: float = Field(
        30.0, description="ice-flow direction of the lineations, ENU (0 = east)")
    lineation_spread_deg: float = Field(
        6.0, ge=0, le=90, description="std of a lineation's direction about the ice flow")
    lineation_length_m: Range = (400.0, 2000.0)
    lineation_width_m: Range = (8.0, 30.0)
    lineation_height_m: Range = (1.0, 5.0)
    ploughmarks_per_km2: float = Field(
        0.0, ge=0, description="iceberg ploughmarks per km^2: sinuous furrows with berms, "
        "any direction")
    ploughmark_length_m: Range = (300.0, 1500.0)
    ploughmark_width_m: Range = (10.0, 40.0)
    ploughmark_depth_m: Range = (1.0, 5.0)
    scarps_per_km2: float = Field(
        0.0, ge=0, description="fault scarps per km^2: straight steps that die out at the ends")
    scarp_length_m: Range = (500.0, 2500.0)
    scarp_height_m: Range = (3.0, 15.0)
    grid_path: Path | None = Field(
        None, description="a real seabed grid (BAG) replaces the regional plane and the fractal "
        "relief (base_depth_m, regional_slope, fractal_*); the survey is centred on its data")


class TrajectoryConfig(StrictModel):
    """Lawnmower lines, cross lines at other headings and the turns between them."""

    vehicle: Literal["auv", "surface"]
    n_lines: int = Field(ge=1, le=10_000)
    line_length_m: float = Field(gt=0, le=1e6)
    line_spacing_m: float = Field(gt=0)
    line_heading_deg: float = Field(description="heading of the first line, ENU (0 = east)")
    cross_line_headings_deg: list[float] = Field(
        description="cross lines through the area centre, relative to the lines' heading"
    )
    speed_mps: float = Field(gt=0)
    speed_variation: float = Field(ge=0, lt=0.5, description="relative speed fluctuation")
    turn_radius_m: float = Field(gt=0)
    altitude_m: float = Field(gt=0, description="AUV height above the seabed")
    altitude_smoothing_s: float = Field(gt=0, description="AUV depth follows terrain slowly")
    roll_amplitude_deg: float = Field(ge=0)
    roll_period_s: float = Field(gt=0)
    pitch_amplitude_deg: float = Field(ge=0)
    pitch_period_s: float = Field(gt=0)
    heave_amplitude_m: float = Field(ge=0, description="surface vehicles only")
    control_rate_hz: float = Field(10.0, gt=0, le=1000,
                                   description="rate of the steering simulation")


class MbesConfig(StrictModel):
    """Across-track multibeam fan, ray-cast against the terrain from the true pose."""

    swath_deg: float = Field(gt=0, lt=170)
    n_beams: int = Field(ge=2, le=4096)
    ping_rate_hz: float = Field(gt=0, le=1000)
    max_range_m: float = Field(gt=0)
    range_noise_frac: float = Field(ge=0, description="range noise std as fraction of range")
    dropout_prob: float = Field(ge=0, lt=1, description="probability a beam returns nothing")
    outlier_prob: float = Field(ge=0, lt=1, description="probability of a spike (0 = off)")
    refraction_bias_frac: float = Field(
        ge=0, description="range bias at the outermost beam as a fraction of range (0 = off)"
    )
    attitude_latency_s: float = Field(ge=0, description="sonar attitude lag (0 = off)")


class SensorsConfig(StrictModel):
    """IMU, DVL, depth sensor, and an INS's attitude; noise values default from the `quality`
    preset, the navigation errors' structure from the `family` preset at its `level`
    (docs/simulator.md)."""

    quality: Literal["good", "poor"] = "poor"
    family: Literal["compass", "gyro", "dvl_scale", "dvl_drift", "misalignment"] | None = Field(
        None, description="navigation error family (its preset, at `level`, overrides "
        "`quality`'s heading and DVL values): compass (magnetic heading, deviation by heading), "
        "gyro (an INS's heading: a random walk from a calibrated start), dvl_scale (a constant "
        "DVL scale error), dvl_drift (a drifting one), misalignment (the DVL's axes turned "
        "from the vehicle's); none: `quality` alone")
    level: Literal["mild", "strong"] = Field("strong", description="drift level of the family")
    imu_rate_hz: float = Field(gt=0, le=10_000)
    dvl_rate_hz: float = Field(gt=0, le=1000)
    depth_rate_hz: float = Field(gt=0, le=1000)
    gyro_noise_dps: float = Field(ge=0, description="gyro white noise std per sample, deg/s")
    gyro_bias_dps: float = Field(ge=0, description="std of the constant gyro bias, deg/s")
    accel_noise_mps2: float = Field(ge=0)
    accel_bias_mps2: float = Field(ge=0)
    mag_field_ut: float = Field(gt=0, description="total magnetic field strength")
    mag_dip_deg: float = Field(ge=-90, le=90, description="inclination, + = field points down")
    mag_noise_ut: float = Field(ge=0)
    mag_bias_ut: float = Field(ge=0, description="hard-iron bias magnitude (body frame)")
    heading_source: Literal["compass", "ins"] = Field(
        "compass", description="compass: dead reckoning filters the IMU and magnetometer; ins: "
        "the survey carries an INS's attitude (ins_*), which dead reckoning takes")
    ins_rate_hz: float = Field(10.0, gt=0, le=1000, description="rate of the INS's attitude output")
    ins_heading_sigma_deg: float = Field(
        0.1, ge=0, description="the INS's heading error at the start (its alignment), 1 sigma")
    ins_heading_walk_deg_per_sqrt_h: float = Field(
        0.5, ge=0, description="random walk of the INS's heading error")
    ins_tilt_sigma_deg: float = Field(0.02, ge=0, description="white noise of its roll and pitch")
    dvl_noise_mps: float = Field(ge=0)
    dvl_scale_error: float = Field(ge=0, lt=0.2, description="std of the DVL scale factor error")
    dvl_scale_offset: float = Field(
        0.0, gt=-0.2, lt=0.2, description="a known scale error added to the random one (a "
        "family's level)")
    dvl_scale_walk_per_sqrt_h: float = Field(
        0.0, ge=0, lt=0.2, description="random walk of the DVL scale error (sound speed, "
        "water-track changes)")
    dvl_misalignment_deg: float = Field(
        0.0, ge=-20, le=20, description="yaw of the DVL's axes in the vehicle frame")
    dvl_dropout_per_hour: float = Field(ge=0, description="bottom-lock losses per hour")
    dvl_dropout_mean_s: float = Field(gt=0, description="mean duration of a bottom-lock loss")
    depth_noise_m: float = Field(ge=0)
    depth_bias_m: float = Field(ge=0, description="std of the constant depth sensor bias")

    @model_validator(mode="before")
    @classmethod
    def _apply_quality(cls, data: Any) -> Any:
        """Quality's values, then the family's at its level over them, then the explicit ones
        (unknown names are left for validation to report)."""
        if not isinstance(data, dict) or data.get("quality", "poor") not in SENSOR_QUALITY:
            return data
        levels = NAVIGATION_FAMILIES.get(data.get("family"), {})
        family = levels.get(data.get("level", "strong"), {})
        return deep_merge(deep_merge(SENSOR_QUALITY[data.get("quality", "poor")], family), data)


class FixesConfig(StrictModel):
    """Absolute position fixes the simulated survey carries (`Survey.fixes`)."""

    gnss: bool = Field(False, description="surface GNSS fixes at the start and the end of the dive")
    gnss_sigma_m: float = Field(1.0, gt=0, description="their error, 1 sigma per horizontal axis "
                                "(a standard receiver: about 2.5 m horizontal at 95 %)")
    usbl_interval_s: float = Field(0.0, ge=0, description="a USBL fix every this many seconds "
                                   "(0: none)")
    usbl_sigma_m: float = Field(3.0, gt=0, description="USBL error, 1 sigma per horizontal axis")
    usbl_outlier_prob: float = Field(0.05, ge=0, lt=1, description="share of USBL fixes that "
                                     "are outliers (multipath, a lost reply)")
    usbl_outlier_m: float = Field(60.0, ge=0, description="typical size of an outlier's error")


class SimulationConfig(StrictModel):
    """The built-in survey simulator; `preset` fills every value not given explicitly."""

    preset: Literal["deep", "shallow", "glacial", "plain", "bag"] = "deep"
    scale: float = Field(1.0, gt=0, le=1000,
                         description="area factor; 23 gives an Antarctica-sized survey")
    terrain: TerrainConfig
    trajectory: TrajectoryConfig
    mbes: MbesConfig
    sensors: SensorsConfig
    fixes: FixesConfig = FixesConfig()

    @model_validator(mode="before")
    @classmethod
    def _apply_preset(cls, data: Any) -> Any:
        return _with_preset(data, "preset", "deep", SURVEY_PRESETS)

    @model_validator(mode="after")
    def _bag_needs_its_grid(self) -> "SimulationConfig":
        if self.preset == "bag" and self.terrain.grid_path is None:
            raise ValueError("the bag preset needs terrain.grid_path, a BAG seabed grid (e.g. "
                             "../shared/data/real/JD211_public_Release_1-4_UTM.bag)")
        return self

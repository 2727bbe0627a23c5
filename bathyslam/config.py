"""Configuration: pydantic models, one per stage, loaded from YAML with `--set` overrides.

Every model forbids unknown keys (a typo must fail, not be ignored). Errors come out as a
single `ConfigError` line naming the file, the dotted key and the problem.
"""

from __future__ import annotations

import copy
import difflib
import math
import reprlib
import typing
from pathlib import Path
from typing import Annotated, Any, Literal, Sequence

import yaml
from pydantic import (AfterValidator, BaseModel, ConfigDict, Field, PlainValidator, PrivateAttr,
                      ValidationError, model_validator)

from bathyslam.errors import ConfigError
from bathyslam.sim.presets import NAVIGATION_FAMILIES, SENSOR_QUALITY, SURVEY_PRESETS, deep_merge

def _ordered(value: tuple[float, float]) -> tuple[float, float]:
    if value[0] > value[1]:
        raise ValueError(f"range must be [low, high], got [{value[0]}, {value[1]}]")
    return value


Range = Annotated[tuple[float, float], AfterValidator(_ordered)]


def _cap(value: Any) -> int | str:
    """A per-keyframe cap: "auto" or a count (one message, not one per union branch)."""
    if value == "auto" or (type(value) is int and value >= 0):
        return value
    raise ValueError("expected auto or a whole number >= 0 (0: no cap)")


Cap = Annotated[int | Literal["auto"], PlainValidator(_cap)]  # a per-keyframe cap


def _length(value: Any) -> float | str:
    """A length the survey can set: "auto" or a finite number of metres > 0."""
    if value == "auto":
        return value
    if isinstance(value, (int, float)) and not isinstance(value, bool) \
            and math.isfinite(value) and value > 0:
        return float(value)
    raise ValueError("expected auto or a finite number of metres > 0")


Length = Annotated[float | Literal["auto"], PlainValidator(_length)]  # "auto": scales.py
MAX_WORKERS = 1024


def _with_preset(data: Any, key: str, default: str, presets: dict) -> Any:
    """`data` with the values of its named preset filled in underneath (explicit ones win);
    an unknown preset name is left for validation to report."""
    if isinstance(data, dict) and data.get(key, default) in presets:
        return deep_merge(presets[data.get(key, default)], data)
    return data


class StrictModel(BaseModel):
    """Base model: unknown keys are errors, assignments are validated, NaN and infinities are
    refused (no setting here means anything with them)."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True, allow_inf_nan=False)


class DatasetConfig(StrictModel):
    """Where the survey comes from."""

    format: Literal["auto", "synthetic", "bathyslam", "auvlib", "seaward", "table", "gsf",
                    "kongsberg_all", "kmall", "xtf"] = Field(
        "auto", description="reader to use; 'auto' guesses it from `path` (no path: "
        "synthetic); 'synthetic' simulates from `simulation`")
    path: Path | list[Path] | None = Field(
        None, description="survey file or folder, a glob ('lines/*.kmall') or a list of line "
        "files merged in time order (not for synthetic)")
    crs: str = Field("auto", pattern=r"^(?i:auto|epsg:\d{4,6}|\d{4,6})$",
                     description="projected CRS of the survey: 'auto' (UTM zone of the first fix "
                     "for geographic positions; none for projected ones) or an EPSG code, e.g. "
                     "EPSG:32631")
    truth: Path | None = Field(
        None, description="optional ground truth: a bathyslam survey with the same ping times")
    fixes: Path | None = Field(
        None, description="absolute position fixes (surface GNSS, USBL): a CSV with a header, "
        "columns time (POSIX s, the survey's clock), lat,lon (WGS84 deg) or x,y (m, the "
        "survey's CRS or frame) and sigma_m (1 sigma, horizontal); replaces the survey's own")
    frame: Literal["vehicle", "world"] = Field(
        "vehicle", description="frame of the soundings of a `table` survey")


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
    pockmarks_per_km2: float = Field(ge=0, description="pockmarks/scours (depressions) per km^2 (Poisson)")
    pockmark_depth_m: Range
    pockmark_radius_m: Range
    roughness_patches_per_km2: float = Field(ge=0, description="sediment patches of other roughness per km^2 (Poisson)")
    patch_radius_m: Range
    patch_roughness_m: Range = Field(description="std of the patch's fine relief")
    boulder_fields_per_km2: float = Field(ge=0, description="boulder fields per km^2 (Poisson)")
    boulders_per_field: int = Field(ge=0)
    boulder_field_radius_m: Range
    boulder_height_m: Range
    boulder_radius_m: Range
    ripple_fields_per_km2: float = Field(ge=0, description="ripple/sand-wave fields per km^2 (Poisson)")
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


class NavigationConfig(StrictModel):
    """Dead reckoning (paper III-A): Madgwick attitude + Kalman position, or provided poses."""

    mode: Literal["auto", "filter", "provided"] = Field(
        "auto", description="auto: filter IMU/DVL/depth when present, else provided poses")
    madgwick_gain: float = Field(0.033, gt=0, le=1, description="Madgwick beta (MARG)")
    attitude_rate_hz: float = Field(10.0, gt=0, le=1000, description="IMU block-averaged to this rate")
    magnetic_declination_deg: float = Field(0.0, ge=-180, le=180,
                                            description="true minus magnetic north")
    velocity_walk_mps_per_sqrt_s: float = Field(
        0.02, gt=0, description="random walk of body velocity between DVL fixes")
    dvl_sigma_mps: float = Field(0.01, gt=0, description="DVL velocity noise per axis")
    depth_sigma_m: float = Field(0.1, gt=0, description="depth sensor noise")
    depth_bias_sigma_m: float = Field(0.1, ge=0, description="depth sensor offset, 1 sigma")
    initial_position_sigma_m: float = Field(0.5, gt=0, description="start fix uncertainty")
    roll_pitch_sigma_deg: float = Field(0.3, gt=0, description="attitude filter tilt error")
    heading_bias_sigma_deg: float = Field(
        1.0, gt=0, description="the heading's error at the start, 1 sigma: a compass's constant "
        "offset, an INS's alignment (rotates the DR track about its start)")
    compass_deviation_sigma_deg: float = Field(
        1.0, ge=0, description="heading error that varies with heading (hard iron), 1 sigma")
    heading_walk_deg2_per_km: float = Field(
        0.02, ge=0, description="variance growth of the slowly varying heading error")
    heading_white_deg: float = Field(
        0.1, gt=0, description="white noise of the heading from keyframe to keyframe (where "
        "the graph's heading model starts its search)")
    dvl_scale_sigma: float = Field(0.01, ge=0, description="DVL scale factor uncertainty")
    dvl_misalignment_sigma_deg: float = Field(
        1.0, ge=0, le=20, description="yaw misalignment of the DVL's axes, 1 sigma")
    provided_sigma_frac: float = Field(
        0.01, gt=0, description="provided poses: horizontal sigma per metre travelled")
    provided_sigma_z_m: float = Field(0.5, gt=0, description="provided poses: vertical sigma")
    jump_m: float = Field(
        1.0, ge=0, description="a ping-to-ping step that departs from the local motion by more "
        "than this is a navigation jump (a fix, a bottom-lock regain): submaps stop there and "
        "poses across it get its size as sigma (0 = off)")


class SubmapConfig(StrictModel):
    """Keyframes and their submaps (paper III-B)."""

    keyframe_spacing_m: Length = Field("auto", description="travel between keyframes (auto: d / 2)")
    half_window_pings: int = Field(250, ge=0, description="+-n pings accumulated (ref. 250)")
    crop: Literal["square", "cylinder"] = "square"
    crop_frame: Literal["world", "vehicle"] = "world"
    crop_half_size_m: Length = Field(
        "auto", description="d: 100 m deep sea, 10 m rivers/lakes (auto: from the survey's depth "
        "and swath width, scales.py)")
    n_points: int = Field(8192, ge=16, description="points sampled per submap (ref. 8192)")
    min_points: int = Field(1024, ge=16, description="keyframes with fewer cropped points are skipped")


class PlaceConfig(StrictModel):
    """Position-free place recognition (`pcss.place_score`): masked NCC of high-passed height
    grids over every shift and a few yaws (values chosen leave-one-family-out,
    benchmarks/results/place_recognition.md)."""

    cells: int = Field(32, ge=4, le=512, description="grid cells across a crop (2 d)")
    highpass_frac: float = Field(0.1, ge=0, le=10, description="sigma of the low-pass removed "
                                 "from the heights / grid side (0: the heights as they are)")
    yaw_deg: float = Field(15.0, ge=0, le=180, description="yaws searched: +- this about the "
                           "DR axes (the DR heading error)")
    yaw_step_deg: float = Field(5.0, gt=0, le=90, description="step of the yaw search")
    min_overlap: float = Field(0.5, gt=0, le=1, description="least shared cells / the smaller "
                               "crop's cells of a shift")


class PcssConfig(StrictModel):
    """The paper's detector (III-C, III-D): feature maps, similarity, candidate search."""

    neighbours: int = Field(100, ge=3, description="M nearest neighbours incl. the point (ref. 100)")
    curvature: Literal["surface_variation", "quadric"] = Field(
        "surface_variation", description="authors' code: surface_variation; paper Eq. (4): quadric")
    pairing: Literal["nearest", "all_pairs"] = Field(
        "nearest", description="authors' code: nearest (DR frame); paper Eq. (10): all_pairs")
    nearest_search: Literal["grid", "exact"] = Field(
        "grid", description="the nearest pairing's partner: grid (nearest in plan, read from a "
        "grid of half the point spacing, exact 3-D where depth decides; 5x faster) or exact "
        "(3-D KD-tree, the authors' code)")
    score_threshold: float = Field(2.95, description="gamma: a loop if Gamma > gamma (ref. 2.95)")
    exclude_recent_pings: int = Field(1000, ge=0, description="skip candidates this close in time")
    gating: bool = Field(True, description="skip pairs whose DR distance is implausible")
    gate_sigmas: float = Field(3.0, gt=0, description="DR uncertainty allowed by the gate")
    retrieval_top_k: Cap = Field(
        "auto", description="score only the k best gated candidates per keyframe (0 = every "
        "one: cost grows with the survey; auto = the keyframes of retrieval_passes passes)")
    retrieval_passes: int = Field(4, ge=1, le=1000, description="auto retrieval_top_k: passes "
                                  "over the query's crop whose keyframes are scored")
    retrieval: Literal["position", "descriptor"] = Field(
        "position", description="how the top k are ranked: position (least of the DR gate used) "
        "or descriptor (nearest map quantiles, position-free)")
    epsilon: float = Field(2.220446049250313e-16, gt=0, description="S's denominator guard")
    place: PlaceConfig = Field(default_factory=PlaceConfig,
                               description="the position-free score (pcss.place_score)")
    place_search: bool = Field(
        False, description="also propose, per keyframe, gated candidates PCSS missed whose "
        "place score passes place_threshold (revisits the estimate puts further apart than the "
        "crop); ~2.5 ms per pair scored")
    place_threshold: float = Field(20.0, description="least place score of a proposal (chosen "
                                   "on the bench families: negatives' 99th percentile 13-21)")
    place_top_k: int = Field(1, ge=1, le=64, description="place proposals per keyframe")
    place_gate_sigmas: float = Field(
        6.0, gt=0, description="the place search also looks past the detector's gate, out to "
        "this many sigmas: revisits the DR sigma understates are found and verified, and the run "
        "warns (the graph's odometry has the same sigma and drops them)")
    place_candidates: int = Field(16, ge=0, le=1024, description="most keyframes past the gate "
                                  "place-scored per keyframe (those using least of the wider gate)")


class VerificationConfig(StrictModel):
    """ICP verification of detected loops; lengths given as fractions scale with d."""

    enabled: bool = Field(True, description="register loops before they enter the graph")
    max_per_query: Cap = Field(
        "auto", description="verify at most this many loops per query keyframe, those "
        "using least of their gate first (0 = all; auto = the keyframes of passes passes)")
    passes: int = Field(2, ge=1, le=1000, description="auto max_per_query: passes over the "
                        "query's crop whose loops are registered")
    per_pass: int = Field(0, ge=0, le=1000, description="loops registered per query and "
                          "revisiting pass at most (0 = no limit; a pass: matches fewer than "
                          "the keyframes of a pass apart along the track)")
    method: Literal["small_gicp", "open3d_gicp", "kiss_icp"] = Field(
        "small_gicp", description="fine registration back end (small_gicp measured best)")
    coarse_cell_frac: float = Field(0.02, ge=1e-3, description="height-grid cell of the coarse search / d")
    min_coarse_ncc: float = Field(0.85, ge=-1, le=1, description="least height-grid NCC to try ICP")
    correspondence_schedule: list[Annotated[float, Field(gt=0)]] = Field(
        [2.0, 0.5], min_length=1, description="ICP max correspondence distance per round / cell")
    voxel_schedule: list[Annotated[float, Field(gt=0)]] = Field(
        [0.04, 0.02], min_length=1, description="ICP down-sampling voxel per round / d (the "
        "last round's clouds are also the checks')")
    iteration_schedule: list[Annotated[int, Field(ge=1)]] = Field(
        [10, 15], min_length=1, description="ICP iterations per round at most (in the wide "
        "round a loop converges in 10 or fewer or slides on to any cap: with 10 instead of 30, "
        "verification took 25-33 % less on the 30 % bench survey, for the same loops)")
    convergence_frac: float = Field(5e-5, gt=0, description="small_gicp: a round ends when an "
                                    "iteration moves the source less than this / d (5 mm at "
                                    "d = 100 m; the library's 1 mm is a lidar's scale)")
    threads: int = Field(1, ge=1, le=MAX_WORKERS, description="threads of the ICP back end")
    min_overlap: float = Field(0.3, gt=0, le=1, description="voxel intersection / smaller cloud")
    overlap_voxel_frac: float = Field(0.05, gt=0, description="voxel of the overlap measure / d")
    overlap_slack: float = Field(
        0.05, ge=0, le=1, description="ICP starts, and goes on to its next round, only where "
        "the crops' voxel overlap is at least min_overlap less this (at the coarse offset: the "
        "full crops; before a next round: the last round's clouds). On the 30 % bench survey "
        "ICP raised no accepted loop's overlap by more than 0.03, one of 391 by 0.075 at 10 %; "
        "the crops it rejects cost 2x an accepted loop's ICP")
    max_rmse_frac: float = Field(0.0035, gt=0, description="point-to-plane RMS limit / d (scale it "
                                 "with the sonar's range noise on real data)")
    noise_floor_frac: float = Field(0.001, gt=0, description="least residual sigma / d")
    covariance_scale: float = Field(300.0, gt=0, description="inflates sigma^2 (JtJ)^-1 for "
                                    "correlated soundings")
    degeneracy_ratio: float = Field(0.002, gt=0, lt=1, description="weak if eigenvalue / largest < this")
    inflate_sigma_m: float = Field(1000.0, gt=0, description="sigma given to weak directions")

    @model_validator(mode="after")
    def _one_length_per_round(self) -> "VerificationConfig":
        n = len(self.correspondence_schedule)
        if not len(self.voxel_schedule) == len(self.iteration_schedule) == n:
            raise ValueError(f"correspondence_schedule, voxel_schedule and iteration_schedule "
                             f"need one entry per ICP round each (lengths {n}, "
                             f"{len(self.voxel_schedule)}, {len(self.iteration_schedule)})")
        return self


class GraphConfig(StrictModel):
    """The gtsam pose graph and its solvers."""

    robust_kernel: Literal["cauchy", "huber", "none"] = Field("cauchy", description="loop kernel")
    kernel_width: float = Field(3.0, gt=0, description="kernel width, in whitened units of the "
                                "6-D residual norm (chi2_6 95 % = 3.5)")
    batch: Literal["lm", "gnc", "none"] = Field(
        "lm", description="final batch solve after iSAM2: Levenberg-Marquardt, GNC or none")
    reject_weight: float = Field(0.1, ge=0, lt=1, description="drop loops whose robust weight at "
                                 "the solution is below this, then solve again (0 = keep all)")
    lone_loops: Literal["drop", "keep"] = Field(
        "drop", description="a loop that no other kept loop confirms (none joins keyframes "
        "within d along the track of both its ends): drop it before the last solve, or keep it")
    relinearize_threshold: float = Field(0.01, gt=0, description="iSAM2 relinearisation threshold")
    window_keyframes: int = Field(8, ge=1, le=4096, description="keyframes searched, scored and "
                                  "verified together in one estimate (in parallel), before "
                                  "their loops update it")
    depth_factor: bool = Field(True, description="a depth factor on every keyframe at its DR z "
                               "(the pressure sensor measures it absolutely; sigma: the "
                               "depth sensor's noise and offset, or provided_sigma_z_m; none "
                               "for a filter without a depth sensor)")
    tilt_factor: bool = Field(False, description="a roll and pitch factor on every keyframe at "
                              "its DR tilt (sigma: navigation.roll_pitch_sigma_deg); off: with "
                              "the depth held, loops and odometry tilt the keyframes better")
    calibration: bool = Field(True, description="the batch solve estimates the survey's "
                              "calibration, one of each term for the survey: the DVL's scale "
                              "error and yaw misalignment (priors: navigation.dvl_scale_sigma, "
                              "dvl_misalignment_sigma_deg) and the swath's across-track scale "
                              "(swath_scale_sigma), and takes the crops' distortion by them out "
                              "of the loops; iSAM2 has the DVL's as independent noise on every "
                              "edge")
    swath_scale_sigma: float = Field(0.005, ge=0, lt=0.1, description="prior sigma of the "
                                     "swath's across-track scale error (the sonar's sound "
                                     "speed), which stretches every crop across its track; "
                                     "estimated only with two fixes or more (loops alone see "
                                     "the DVL's scale against it; 0: never)")
    scale_drift_knot_m: float = Field(1000.0, ge=0, description="the DVL scale's drift along "
                                      "the track: knots this far apart (16 at most), its walk "
                                      "as the evidence chooses (0 among them: constant; this 0: "
                                      "a constant scale, no drift tried)")
    heading_model: Literal["auto", "random_walk", "compass", "none"] = Field(
        "auto", description="the batch solve carries DR's heading error as states: a random walk "
        "from the start's stated sigma, white noise, and a compass deviation by heading, each "
        "as the evidence chooses (auto); random_walk: never the deviation; compass: the "
        "deviation and no walk (a compass's assumption); none: no states, the odometry's "
        "relative yaw as iSAM2 has it, keyframe 0's heading held")
    prior_sigma_deg: float = Field(0.01, gt=0, description="prior on the first keyframe: rotation, "
                                   "where nothing else holds its heading (heading_model none)")
    prior_sigma_m: float = Field(0.01, gt=0, description="least prior sigma of the first "
                                 "keyframe's position (its own: navigation.initial_position_sigma_m; "
                                 "free where there are fixes)")
    odometry_sigma_floor_deg: float = Field(0.01, ge=0, description="least odometry rotation sigma")
    odometry_sigma_floor_m: float = Field(0.01, ge=0, description="least odometry position sigma")


class MappingConfig(StrictModel):
    """The corrected map: survey lines, the consistency grid and the outputs."""

    cell_frac: float = Field(0.05, ge=1e-3, description="consistency / depth grid cell / d")
    line_turn_deg: float = Field(20.0, gt=0, description="heading change that ends a survey line")
    line_window_frac: float = Field(0.2, gt=0, description="track either side for that change / d")
    min_line_frac: float = Field(1.0, ge=0, description="shortest survey line kept / d")
    grid_cell_m: Length = Field("auto", description="cell of the GeoTIFF / BAG depth grids (auto: "
                                "NOAA's resolution for the depth, coarsened until the soundings "
                                "fill it, scales.py)")
    vertical: Literal["depth", "elevation"] = Field(
        "depth", description="z of the grids and the LAZ: depth (positive down) or elevation "
        "(positive up), from the survey's vertical reference")
    write_ply: bool = Field(True, description="write map_before.ply and map_after.ply")
    write_laz: bool = Field(True, description="write soundings_after.laz")
    write_bag: bool = Field(True, description="write map_after.bag (BAG 1.6) for a survey "
                            "with a CRS")
    recording_points: int = Field(1_000_000, ge=1000, description="points per map in recording.rrd")


class ComputeConfig(StrictModel):
    """Where per-keyframe work runs (results do not depend on it)."""

    executor: Literal["serial", "processes", "dask"] = Field(
        "processes", description="serial, a local process pool, or a dask.distributed cluster")
    workers: int = Field(0, ge=0, le=MAX_WORKERS, description="processes for per-keyframe work; 0 = all cores")
    scheduler: str | None = Field(None, description="dask scheduler address, e.g. tcp://host:8786")
    connect_timeout_s: float = Field(10.0, gt=0, description="how long to wait for the scheduler")


class OutputConfig(StrictModel):
    """Where `run` writes when no `-o` is given."""

    root: Path = Path("runs")


class BathySlamConfig(StrictModel):
    """Root configuration of a bathyslam run."""

    seed: int = Field(0, ge=0, lt=2**63, description="seed of every random choice")
    dataset: DatasetConfig = DatasetConfig()
    simulation: SimulationConfig | None = None
    navigation: NavigationConfig = NavigationConfig()
    submaps: SubmapConfig = SubmapConfig()
    pcss: PcssConfig = PcssConfig()
    verification: VerificationConfig = VerificationConfig()
    graph: GraphConfig = GraphConfig()
    mapping: MappingConfig = MappingConfig()
    compute: ComputeConfig = ComputeConfig()
    output: OutputConfig = OutputConfig()

    _source: Path | None = PrivateAttr(None)

    @model_validator(mode="after")
    def _check_dataset(self) -> BathySlamConfig:
        if self.dataset.format == "auto" and self.dataset.path is None and (
                "dataset" not in self.model_fields_set or self.simulation is not None):
            self.dataset.format = "synthetic"  # no dataset named at all: the built-in survey
        if self.dataset.format == "synthetic" and self.simulation is None:
            self.simulation = SimulationConfig()
        return self

    @property
    def scales_resolved(self) -> bool:
        """Whether d, the keyframe spacing and the grid cell are numbers (`scales.for_survey`)."""
        return "auto" not in (self.submaps.crop_half_size_m, self.submaps.keyframe_spacing_m,
                              self.mapping.grid_cell_m)

    @property
    def name(self) -> str:
        """Short name of the config (its file stem), used for run folders."""
        return self._source.stem if self._source else "bathyslam"

    def resolved(self) -> BathySlamConfig:
        """This config with each "auto" cap replaced by its number (`search_caps`)."""
        top_k, per_query = search_caps(self)
        out = self.model_copy(update={
            "pcss": self.pcss.model_copy(update={"retrieval_top_k": top_k}),
            "verification": self.verification.model_copy(update={"max_per_query": per_query})})
        out._source = self._source
        return out


def keyframes_per_pass(submaps: SubmapConfig) -> int:
    """Keyframes of one straight pass whose crops can share ground with a keyframe's: those
    within sqrt(2) d of it, either side: ceil(2 sqrt(2) d / spacing)."""
    return math.ceil(2 * math.sqrt(2) * submaps.crop_half_size_m / submaps.keyframe_spacing_m)


def search_caps(config: BathySlamConfig) -> tuple[int, int]:
    """Pairs scored and loops registered per keyframe at most (0: no cap). "auto" is the
    keyframes of `pcss.retrieval_passes` / `verification.passes` passes over the keyframe's
    crop: a number set by d and the spacing, not by the survey's length or its DR sigma."""
    per_pass = keyframes_per_pass(config.submaps)
    top_k, per_query = config.pcss.retrieval_top_k, config.verification.max_per_query
    return (config.pcss.retrieval_passes * per_pass if top_k == "auto" else top_k,
            config.verification.passes * per_pass if per_query == "auto" else per_query)


def _parse_override(item: str) -> tuple[list[str], Any]:
    if "=" not in item:
        raise ConfigError(f"--set {item!r}: expected section.key=value")
    key, raw = item.split("=", 1)
    parts = [p for p in key.strip().split(".") if p]
    if not parts:
        raise ConfigError(f"--set {item!r}: empty key")
    try:
        value = yaml.safe_load(raw) if raw.strip() else None
    except yaml.YAMLError:
        value = raw
    except (ValueError, RecursionError):  # a 5,000-digit number, a value nested too deep
        raise ConfigError(f"--set {_short(item)}: not a value a config can hold") from None
    return parts, value


def apply_overrides(data: dict, overrides: Sequence[str]) -> dict:
    """Return a copy of `data` with each `a.b.c=value` (value parsed as YAML) set."""
    data = copy.deepcopy(data)
    for item in overrides:
        parts, value = _parse_override(item)
        node = data
        for part in parts[:-1]:
            child = node.get(part)
            if child is None:
                child = node[part] = {}
            if not isinstance(child, dict):
                raise ConfigError(f"--set {item!r}: {part} is not a section")
            node = child
        node[parts[-1]] = value
    return data


def config_keys(model: type[BaseModel] = None, prefix: str = "") -> list[str]:
    """Every dotted key of the config tree (`pcss.score_threshold`, ...)."""
    keys = []
    for name, field in (model or BathySlamConfig).model_fields.items():
        keys.append(prefix + name)
        for sub in (field.annotation, *typing.get_args(field.annotation)):
            if isinstance(sub, type) and issubclass(sub, StrictModel):
                keys += config_keys(sub, f"{prefix}{name}.")
    return keys


def suggest_key(key: str) -> str | None:
    """The valid key nearest to an unknown dotted `key`: a close spelling in the same section,
    else the same name in another section, else the closest key anywhere."""
    keys = config_keys()
    section, _, name = key.rpartition(".")
    leaves = {k: k.rpartition(".")[2] for k in keys}
    siblings = {leaf: k for k, leaf in leaves.items() if k.rpartition(".")[0] == section}
    close = difflib.get_close_matches(name, list(siblings), n=1, cutoff=0.7)
    if close:
        return siblings[close[0]]
    elsewhere = [k for k, leaf in leaves.items() if leaf == name]
    if elsewhere:
        return elsewhere[0]
    close = difflib.get_close_matches(key, keys, n=1, cutoff=0.8)
    return close[0] if close else None


_SHORT = reprlib.Repr()
_SHORT.maxlevel, _SHORT.maxlist, _SHORT.maxdict, _SHORT.maxstring = 2, 4, 4, 60


def _short(value: Any) -> str:
    """A value's repr cut short, without building it whole (a YAML alias bomb expands to
    hundreds of megabytes)."""
    return _SHORT.repr(value)


# keys an earlier release had, and what took their place
REPLACED = {"verification.voxel_frac": "verification.voxel_schedule (a voxel / d per ICP round)",
            "verification.max_iterations": "verification.iteration_schedule (one per ICP round)",
            "verification.coarse_overlap_slack": "verification.overlap_slack (before every ICP "
                                                 "round)",
            "graph.odometry_scale": "graph.calibration (the DVL's scale error and "
                                    "misalignment, the swath's scale)",
            "graph.compass_north": "graph.heading_model (the heading error as states; none: "
                                   "keyframe 0's heading held)"}


def _format_error(source: str, err: ValidationError) -> str:
    first = err.errors()[0]
    key = ".".join(str(p) for p in first["loc"]) or "(root)"
    if first["type"] == "extra_forbidden" and key in REPLACED:
        problem = f"replaced by {REPLACED[key]}"
    elif first["type"] == "extra_forbidden":
        nearest = suggest_key(key)
        problem = f"unknown key (did you mean {nearest}?)" if nearest else "unknown key"
    elif first["type"] == "missing":
        problem = "required key is missing"
    else:
        problem = f"{first['msg']} (got {_short(first.get('input'))})"
    more = len(err.errors()) - 1
    tail = f" (and {more} more problem{'s' if more > 1 else ''})" if more else ""
    return f"{source}: {key}: {problem}{tail}"


def config_from_dict(data: dict, source: str = "<config>") -> BathySlamConfig:
    """Validate a plain dict into a config, raising a one-line ConfigError."""
    try:
        return BathySlamConfig.model_validate(data)
    except ValidationError as err:
        raise ConfigError(_format_error(source, err)) from None


def load_config(path: str | Path, overrides: Sequence[str] = ()) -> BathySlamConfig:
    """Load a YAML config, apply `section.key=value` overrides and validate it."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise ConfigError(f"{path}: config file not found") from None
    except OSError as err:
        raise ConfigError(f"{path}: cannot read config ({err.strerror})") from None
    except UnicodeDecodeError as err:
        raise ConfigError(f"{path}: not UTF-8 text (byte {err.start})") from None
    try:
        data = yaml.safe_load(text) or {}
    except (ValueError, RecursionError):  # Python's 4,300-digit int limit, deep nesting
        raise ConfigError(f"{path}: holds a number too long or nesting too deep for a "
                          "config") from None
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark else ""
        raise ConfigError(f"{path}: not valid YAML{where}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: top level must be a mapping of sections")
    config = config_from_dict(apply_overrides(data, overrides), str(path))
    config._source = path
    return config


def dump_config(config: BathySlamConfig) -> str:
    """The effective config as YAML (what a run used, every default filled in), and in a
    closing comment the numbers its "auto" caps stand for."""
    text = yaml.safe_dump(config.model_dump(mode="json"), sort_keys=False)
    if "auto" in (config.submaps.crop_half_size_m, config.submaps.keyframe_spacing_m):
        return text + "# auto scales are set from the survey when it is read (scales.py)\n"
    top_k, per_query = search_caps(config)
    return (text
            + f"# caps per keyframe ({keyframes_per_pass(config.submaps)} keyframes a pass): "
            f"pcss.retrieval_top_k {config.pcss.retrieval_top_k} = {top_k}, "
            f"verification.max_per_query {config.verification.max_per_query} = {per_query}"
            " (0: no cap)\n")

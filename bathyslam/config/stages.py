"""The stages' schema: where the survey comes from, and one model per stage (navigation,
submaps, PCSS, verification, graph, mapping, compute, output) under `BathySlamConfig`."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field, PrivateAttr, model_validator

from bathyslam.config.fields import MAX_WORKERS, Cap, Length, StrictModel
from bathyslam.config.simulation import SimulationConfig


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


class NavigationConfig(StrictModel):
    """Dead reckoning (paper III-A): Madgwick attitude + Kalman position, or provided poses."""

    mode: Literal["auto", "filter", "provided"] = Field(
        "auto", description="auto: filter IMU/DVL/depth when present, else provided poses")
    madgwick_gain: float = Field(0.033, gt=0, le=1, description="Madgwick beta (MARG)")
    attitude_rate_hz: float = Field(10.0, gt=0, le=1000,
                                    description="IMU block-averaged to this rate")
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
    min_points: int = Field(1024, ge=16,
                            description="keyframes with fewer cropped points are skipped")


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

    neighbours: int = Field(100, ge=3,
                            description="M nearest neighbours incl. the point (ref. 100)")
    curvature: Literal["surface_variation", "quadric"] = Field(
        "surface_variation", description="authors' code: surface_variation; paper Eq. (4): quadric")
    pairing: Literal["nearest", "all_pairs"] = Field(
        "nearest", description="authors' code: nearest (DR frame); paper Eq. (10): all_pairs")
    nearest_search: Literal["grid", "exact"] = Field(
        "grid", description="the nearest pairing's partner: grid (nearest in plan, read from a "
        "grid of half the point spacing, exact 3-D where depth decides; 3-4x faster) or exact "
        "(the exact 3-D nearest, the authors' pairs, from plan buckets)")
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
    coarse_cell_frac: float = Field(0.02, ge=1e-3,
                                    description="height-grid cell of the coarse search / d")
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
    degeneracy_ratio: float = Field(0.002, gt=0, lt=1,
                                    description="weak if eigenvalue / largest < this")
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
                                 "keyframe's position (its own: "
                                 "navigation.initial_position_sigma_m; "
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
    workers: int = Field(0, ge=0, le=MAX_WORKERS,
                         description="processes for per-keyframe work; 0 = all cores")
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

"""Command line: `python -m bathyslam {run,loops,evaluate,benchmark,simulate,info,dump-config}`.

The CLI only parses arguments and prints; the work lives in the stage modules. Any
`BathyslamError` (bad config, bad survey file) becomes one line on stderr and exit code 2.
"""

from __future__ import annotations

import logging
import shlex
import signal
import sys
import warnings
from datetime import datetime
from enum import Enum
from pathlib import Path
from typing import List, Optional

import click
import typer
from rich.console import Console
from rich.table import Table

from bathyslam import __version__
from bathyslam.errors import BathyslamError

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="Offline SLAM for multibeam sonar surveys with PCSS loop detection.\n\n"
                       "Start with: python -m bathyslam run configs/synthetic.yaml. "
                       "`dump-config CONFIG` shows every setting a config resolves to.")
console = Console(log_path=False)
err_console = Console(stderr=True)

SetOption = typer.Option(None, "--set", help="override a config value, parsed as YAML; repeatable. "
                         "Example: --set pcss.score_threshold=3.1 (keys: `dump-config CONFIG`)",
                         rich_help_panel="Overrides")
ConfigArgument = typer.Argument(..., metavar="CONFIG", help="run config (YAML), e.g. "
                                "configs/synthetic.yaml; `dump-config` shows all its values")
ResumeOption = typer.Option(False, "--resume", help="continue the unfinished (killed or "
                            "interrupted) run in --output, with the same config")


def _version(value: bool) -> None:
    if value:
        console.print(f"bathyslam {__version__}")
        raise typer.Exit()


@app.callback()
def _root(version: bool = typer.Option(False, "--version", callback=_version, is_eager=True,
                                       help="print the version and exit")) -> None:
    """bathyslam command line."""


def _load(config: Path, overrides: Optional[List[str]]):
    from bathyslam.config import load_config

    return load_config(config, overrides or [])


class SimFormat(str, Enum):
    bathyslam = "bathyslam"
    auvlib = "auvlib"
    gsf = "gsf"


@app.command()
def simulate(config: Path = typer.Argument(..., metavar="CONFIG",
                                           help="config with a `simulation` section, e.g. "
                                                "configs/synthetic.yaml"),
             output: Path = typer.Option(..., "-o", "--output",
                                         help="folder to write into, e.g. runs/sim"),
             fmt: SimFormat = typer.Option(SimFormat.bathyslam, "--format",
                                           help="bathyslam (own format), auvlib (.cereal "
                                                "with DR navigation) or gsf (two GSF line "
                                                "files placed off Belgium); truth beside them"),
             overrides: Optional[List[str]] = SetOption) -> None:
    """Simulate a survey with ground truth and write it.

    Example: python -m bathyslam simulate configs/synthetic.yaml -o runs/sim --format auvlib"""
    from bathyslam.io.native import write_survey
    from bathyslam.sim.simulate import simulate as run_simulation

    cfg = _load(config, overrides)
    if cfg.simulation is None:
        raise BathyslamError(f"{config}: no `simulation` section to simulate from")
    with console.status("simulating survey (terrain, trajectory, MBES, sensors)..."):
        sim = run_simulation(cfg.simulation, cfg.seed, name=cfg.name)
        survey = sim.survey
    if fmt is not SimFormat.bathyslam:
        from bathyslam.navigation import dead_reckon

        with console.status("dead reckoning ..."):
            navigation = dead_reckon(survey, cfg.navigation).poses
    if fmt is SimFormat.auvlib:
        from bathyslam.sim.export import export_auvlib

        with console.status("writing .cereal ..."):
            path, truth = export_auvlib(survey, sim.truth, navigation, output, cfg.name)
        console.print(f"ground truth in {truth}")
    elif fmt is SimFormat.gsf:
        from bathyslam.sim.export import export_gsf

        with console.status("writing GSF line files ..."):
            files, truth = export_gsf(survey, sim.truth, navigation, output, cfg.name)
        path = Path(output)
        console.print(f"{len(files)} GSF line files; ground truth in {truth}")
    else:
        path = write_survey(survey, output, sim.truth)
    console.print(f"wrote {path} ({survey.n_pings} pings, {survey.n_soundings} soundings)")


def _summary_table(summary: dict) -> Table:
    table = Table(title=f"survey {summary['name']}", show_header=False)
    table.add_column("what", style="bold")
    table.add_column("value")

    def add(key: str, value: str) -> None:
        table.add_row(key, value)

    add("source", str(summary["source"]))
    add("pings", f"{summary['pings']:,} ({summary['empty_pings']:,} with no soundings)")
    good = (f": {summary['soundings_good_pct']:.1f} % of the file's, "
            f"{summary['soundings_flagged_pct']:.1f} % flagged by the vendor (withheld)"
            if "soundings_good_pct" in summary else "")
    add("soundings", f"{summary['soundings']:,} (median {summary['beams_per_ping_median']:.0f}"
        f" per ping){good}")
    if "beams_per_ping" in summary:
        lo, mid, hi = summary["beams_per_ping"]
        add("beams per ping", f"{lo} .. {hi} (median {mid:.0f})")
    add("duration", f"{summary['duration_s']:.1f} s at {summary['ping_rate_hz']:.2f} Hz"
        + (f", {summary['start_utc']} to {summary['end_utc']}" if "start_utc" in summary else
           f" (first ping t = {summary['start_time_s']:.3f} s)"))
    if "track_length_m" in summary:
        speed = (f", mean speed {summary['mean_speed_mps']:.2f} m/s"
                 if "mean_speed_mps" in summary else "")
        add("track length", f"{summary['track_length_m'] / 1000:.2f} km{speed} "
            f"({summary['poses_from']})")
    if "heading_deg" in summary:
        h = summary["heading_deg"]
        add("heading", f"{h['start']:.1f} at the start, {h['end']:.1f} at the end, all within "
            f"{h['arc'][0]:.1f} .. {h['arc'][1]:.1f} deg ({h['north']} north)")
    if "lat_deg" in summary:
        add("lat / lon", f"lat {summary['lat_deg'][0]:.6f} .. {summary['lat_deg'][1]:.6f}, "
            f"lon {summary['lon_deg'][0]:.6f} .. {summary['lon_deg'][1]:.6f}")
    if "extent_m" in summary:
        x, y = summary["extent_m"]["x"], summary["extent_m"]["y"]
        add("extent", f"x {x[0]:.1f} .. {x[1]:.1f} m, y {y[0]:.1f} .. {y[1]:.1f} m "
            f"({x[1] - x[0]:.0f} x {y[1] - y[0]:.0f} m)")
        d = summary["depth_range_m"]
        add("depth range", f"{d[0]:.2f} .. {d[1]:.2f} m, re "
            f"{summary.get('vertical_reference', 'unknown')}")
    sensors = summary["sensors"]
    parts = []
    for name, s in sensors.items():
        text = f"{name} ({s['samples']:,} @ {s['rate_hz']:.1f} Hz"
        if "bottom_lock_fraction" in s:
            text += f", bottom lock {100 * s['bottom_lock_fraction']:.1f} %"
        parts.append(text + ")")
    add("sensors", ", ".join(parts) if parts else "none")
    add("navigation", "provided poses" if summary["provided_navigation"] else "none provided")
    origin = summary.get("origin_wgs84")
    add("coordinates", (f"{summary['crs']}, local origin at E {summary['origin_m'][0]:.0f} "
                        f"N {summary['origin_m'][1]:.0f}" if summary.get("crs") else
                        "local frame, no CRS (set dataset.crs for projected input)")
        + (f"; first ping at lat {origin['lat_deg']:.6f}, lon {origin['lon_deg']:.6f}"
           if origin else ""))
    add("ground truth", "yes" if summary["ground_truth"] else "no")
    for key in ("dropped", "mbes_stats"):
        if key in summary:
            add(key.replace("_", " "), ", ".join(f"{k}: {v:,}" for k, v in summary[key].items()))
    return table


@app.command()
def info(path: Path = typer.Argument(..., metavar="PATH",
                                     help="survey file or folder (format from the path), or a "
                                          "config (.yaml), e.g. runs/sim"),
         overrides: Optional[List[str]] = SetOption,
         as_json: bool = typer.Option(False, "--json", help="print the summary as JSON")) -> None:
    """Print a summary of a survey: size, duration, track, extent, depths, sensors, truth.

    Example: python -m bathyslam info runs/sim --json"""
    import json

    from bathyslam.dataset import carried_truth, open_survey
    from bathyslam.io import open_path
    from bathyslam.summary import survey_summary

    if path.suffix in (".yaml", ".yml"):
        cfg = _load(path, overrides)
        with console.status("opening survey..."):
            survey, truth = open_survey(cfg)
    elif overrides:
        raise BathyslamError(f"--set applies to a config; {path} is a survey (give a .yaml "
                             "naming it, or drop --set)")
    else:
        survey = open_path(path)
        truth = carried_truth(path, "auto", survey)
    summary = survey_summary(survey, truth)
    if as_json:
        console.print_json(json.dumps(summary))
    else:
        console.print(_summary_table(summary))


@app.command()
def run(config: Path = ConfigArgument,
        output: Optional[Path] = typer.Option(None, "-o", "--output",
                                              help="run folder, e.g. runs/demo (default: "
                                                   "runs/<config name>-<date>-<time>)"),
        overrides: Optional[List[str]] = SetOption,
        no_viz: bool = typer.Option(False, "--no-viz", help="skip the rerun recording"),
        view: bool = typer.Option(False, "--view", help="open the recording in the rerun viewer"),
        resume: bool = ResumeOption) -> None:
    """Run the SLAM pipeline on a survey and write every output into a run folder.

    The folder is replaced only when the run is complete; a killed or interrupted run
    continues with --resume.

    Example: python -m bathyslam run configs/synthetic.yaml -o runs/demo --set seed=3"""
    run_dir = _pipeline("run", config, output, overrides, resume, visualise=not no_viz,
                        flags=["--no-viz"] if no_viz else [])
    if view and not no_viz:
        from bathyslam.viz import spawn_viewer, viewer_available

        if viewer_available():
            spawn_viewer(Path(run_dir) / "recording.rrd")
        else:
            err_console.print("no display here: open it elsewhere with "
                              f"`rerun {Path(run_dir) / 'recording.rrd'}`")


def _sets(overrides: Optional[List[str]]) -> list[str]:
    return [a for o in overrides or [] for a in ("--set", o)]


def _with_status(cfg, run_dir: Path, work, again: list[str]):
    """Run `work(notify)` under a live status line that follows the stages; on SIGINT, say
    what was finished and the command (`again`) that resumes."""
    from bathyslam.errors import Interrupted

    try:
        with console.status(f"running {cfg.name} into {run_dir} ...") as status:
            def notify(event) -> None:
                if event.kind == "running":
                    status.update(f"{event.text} ...")
                elif event.kind == "said":
                    console.log(event.text, markup=False, highlight=False)
                else:
                    console.log(f"{event.text} done in {event.seconds:.1f} s")

            return work(notify)
    except Interrupted as err:
        command = " ".join(shlex.quote(a) for a in ["python", "-m", "bathyslam", *again])
        err_console.print(f"{err}; {run_dir} is as it was. Continue with: {command}",
                          markup=False, highlight=False, soft_wrap=True)
        sys.exit(130)


def _print_run(cfg, report: dict, run_dir: Path) -> None:
    """The end-of-run tables: the survey, stages and timings, and last the results."""
    from bathyslam.report import RunReport

    rep = RunReport.from_dict(report)
    table = Table(title=f"bathyslam run {cfg.name}: stages")
    table.add_column("stage")
    table.add_column("status")
    table.add_column("time (s)", justify="right")
    for stage in rep.stages:
        table.add_row(stage.name, stage.status, f"{stage.seconds:.2f}")
    for name in rep.skipped_stages:
        table.add_row(name, "[yellow]skipped[/]", "-")
    console.print(_summary_table(rep.survey))
    console.print(table)
    console.print(_results_table(cfg, rep))
    if rep.no_loops_because:
        console.print(f"[yellow]no loops[/]: {rep.no_loops_because}")
    console.print(f"outputs in {run_dir}")


def _results_table(cfg, rep) -> Table:
    """Loops proposed / accepted, ATE and consistency before and after, what DR drifted."""
    table = Table(title="results")
    table.add_column("metric")
    table.add_column("dead reckoning", justify="right")
    table.add_column("optimised", justify="right")
    if rep.max_drift_pct is not None:
        table.add_row("DR max drift (% of distance)", f"{rep.max_drift_pct:.2f}", "")
    if rep.pairs_scored is not None:
        table.add_row(f"loops proposed (Gamma > {cfg.pcss.score_threshold})",
                      f"{rep.loops_proposed:,} of {rep.pairs_scored:,} pairs", "")
    for label, ap in (("paper protocol", rep.paper_ap),
                      ("position-free protocol", rep.position_free_ap)):
        if ap is not None:
            table.add_row(f"detector AP, {label}", f"{ap:.3f}", "")
    for label, count, total, truth in (
            ("loops accepted by verification", rep.accepted, rep.verified, rep.verified_truth),
            ("loops kept by the graph", rep.loops_kept, rep.loop_factors, rep.kept_truth)):
        if count is None:
            continue
        row = f"{count:,} of {total:,}"
        if truth is not None:
            precision = "n/a" if truth.precision is None else f"{truth.precision:.2f}"
            row += f" (precision {precision}, pose error max {truth.pose_error_max_m:.2f} m)"
        table.add_row(label, "", row)
    if rep.ate_m is not None:
        table.add_row("ATE RMSE (m)", f"{rep.ate_m.dr:.2f}", f"{rep.ate_m.optimised:.2f}")
        table.add_row(f"RPE per {rep.rpe_delta_m:.0f} m (m)", f"{rep.rpe_m.dr:.3f}",
                      f"{rep.rpe_m.optimised:.3f}")
    if rep.consistency_m is not None:
        table.add_row("map consistency error (m)", f"{rep.consistency_m.dr:.3f}",
                      f"{rep.consistency_m.optimised:.3f}")
    return table


@app.command()
def evaluate(run_dir: Path = typer.Argument(..., metavar="RUN_DIR",
                                            help="a folder written by `run`, e.g. runs/demo")
             ) -> None:
    """Recompute an existing run's metrics (ATE/RPE, consistency, loop precision).

    Example: python -m bathyslam evaluate runs/demo"""
    from bathyslam.evaluation.run import evaluate_run

    with console.status(f"evaluating {run_dir} ..."):
        metrics = evaluate_run(run_dir)
    table = Table(title=f"evaluation of {run_dir}")
    table.add_column("metric")
    table.add_column("value", justify="right")
    for key, value in _flatten(metrics).items():
        table.add_row(key, f"{value:.4g}" if isinstance(value, float) else str(value))
    console.print(table)
    console.print(f"written to {run_dir / 'evaluation.json'}")


@app.command()
def export(run_dir: Path = typer.Argument(..., metavar="RUN_DIR",
                                          help="a folder written by `run`, e.g. runs/demo"),
           crs: Optional[str] = typer.Option(None, "--crs",
                                             help="reproject into this CRS, e.g. EPSG:32631 (for "
                                                  "a run without a CRS: the one it is in); "
                                                  "EPSG:4326 writes a geographic grid"),
           cell: Optional[float] = typer.Option(None, "--cell", min=1e-3,
                                                help="grid cell in metres on the ground (default: "
                                                     "the run's)")
           ) -> None:
    """Write a run's georeferenced products again (map_before.tif, map_after.tif,
    soundings_after.laz) from its PLY maps, in its CRS or another, at its cell or another.

    Example: python -m bathyslam export runs/demo --crs EPSG:4326 --cell 2"""
    from bathyslam.products import export_run

    with console.status(f"exporting {run_dir} ..."):
        out = export_run(run_dir, crs, cell)
    console.print(f"wrote {', '.join(out['files'])} in {out['crs'] or 'the local frame (no CRS)'}"
                  f" at {out['grid_cell_m']:g} m cells into {run_dir}")


def _flatten(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


@app.command()
def loops(config: Path = ConfigArgument,
          output: Optional[Path] = typer.Option(None, "-o", "--output",
                                                help="run folder, e.g. runs/loops (default: "
                                                     "runs/<config name>-loops-<date>-<time>)"),
          overrides: Optional[List[str]] = SetOption,
          resume: bool = ResumeOption) -> None:
    """Survey -> DR -> keyframes -> PCSS detection: loops.csv, PR curve and AP (with truth).

    Example: python -m bathyslam loops configs/synthetic_shallow.yaml -o runs/loops"""
    _pipeline("loops", config, output, overrides, resume, visualise=False,
              stop_after="detection")


def _pipeline(command: str, config: Path, output: Optional[Path],
              overrides: Optional[List[str]], resume: bool, *, visualise: bool,
              stop_after: str | None = None, flags: list[str] = ()) -> Path:
    """`run` and `loops`: the pipeline into a run folder (default:
    runs/<config name>[-loops]-<date>-<time>) under a status line, then its tables; returns
    the folder. `flags` are the command's options a `--resume` must repeat."""
    from bathyslam.pipeline import run as run_pipeline

    cfg = _load(config, overrides)
    if resume and output is None:
        raise BathyslamError("--resume needs -o/--output: the folder of the run to continue")
    stem = cfg.name if command == "run" else f"{cfg.name}-{command}"
    run_dir = Path(output or cfg.output.root / f"{stem}-{datetime.now():%Y%m%d-%H%M%S}")
    again = [command, str(config), "-o", str(run_dir), *_sets(overrides), *flags, "--resume"]
    report = _with_status(cfg, run_dir, lambda notify: run_pipeline(
        cfg, run_dir, visualise=visualise, notify=notify, stop_after=stop_after,
        resume=resume), again)
    _print_run(cfg, report, run_dir)
    return run_dir


@app.command("benchmark")
def benchmark_cmd(configs: List[Path] = typer.Argument(..., metavar="CONFIG...",
                                                       help="survey configs with ground truth, "
                                                            "e.g. configs/synthetic.yaml"),
                  output: Optional[Path] = typer.Option(None, "-o", "--output",
                                                        help="report folder, e.g. runs/bench "
                                                             "(default: "
                                                             "runs/benchmark-<date>-<time>)"),
                  quick: bool = typer.Option(False, "--quick",
                                             help="30 + 30 pairs, 20 loops per method"),
                  overrides: Optional[List[str]] = SetOption) -> None:
    """PCSS, its ablations and the baselines on the same keyframes and pairs, per survey:
    benchmark.md (AP, timing, SLAM tables), benchmark.json and pr_<survey>.png. The SIFT and
    MapClosures baselines need the `baselines` extra (pip install 'bathyslam[baselines]').

    Example: python -m bathyslam benchmark configs/synthetic.yaml configs/synthetic_shallow.yaml
    --quick"""
    from bathyslam.benchmark import benchmark

    cfgs = [_load(c, overrides) for c in configs]
    out_dir = output or Path("runs") / f"benchmark-{datetime.now():%Y%m%d-%H%M%S}"
    with console.status("benchmark ...") as status:
        def notify(event) -> None:
            if event.kind == "running":
                status.update(f"{event.text} ...")

        command = "python -m bathyslam benchmark " + " ".join(
            [*map(str, configs), *_sets(overrides), *(["--quick"] if quick else [])])
        benchmark(cfgs, Path(out_dir), quick=quick, notify=notify, command=command)
    console.print((Path(out_dir) / "benchmark.md").read_text(), markup=False, highlight=False)
    console.print(f"report in {out_dir}")


@app.command("dump-config")
def dump_config_cmd(config: Path = typer.Argument(..., metavar="CONFIG",
                                                  help="config to resolve, e.g. "
                                                       "configs/antarctica.yaml"),
                    overrides: Optional[List[str]] = SetOption) -> None:
    """Print the effective config with every default and preset value filled in: every key
    `--set` accepts; "auto" scales and format as they are for the survey it names (read for
    them), or left "auto" when it names none.

    Example: python -m bathyslam dump-config configs/synthetic.yaml --set seed=3"""
    from bathyslam.config import dump_config

    cfg = _load(config, overrides)
    named = cfg.dataset.format == "synthetic" or cfg.dataset.path is not None
    if named and (not cfg.scales_resolved or cfg.dataset.format == "auto"):
        from bathyslam.dataset import open_survey
        from bathyslam.scales import for_survey

        try:
            with err_console.status("reading the survey for the values in effect ..."):
                cfg, line = for_survey(cfg, open_survey(cfg).survey)
        except BathyslamError as err:  # the config is still worth seeing: "auto" stays
            line = f"auto values left auto: {' '.join(str(err).split())}"
        if line:
            err_console.print(line, markup=False, highlight=False, soft_wrap=True)
    typer.echo(dump_config(cfg), nl=False)  # as it is: rich would wrap long lines


class _OneLineFormatter(logging.Formatter):
    """`warning: message` on one line, like the error lines (greppable, never wrapped)."""

    def format(self, record: logging.LogRecord) -> str:
        return f"{record.levelname.lower()}: {' '.join(super().format(record).split())}"


def _terminated(signum, frame) -> None:
    raise KeyboardInterrupt


def main() -> None:
    """Entry point: run the app, turning input errors into one line and exit code 2."""
    from bathyslam.compute import keep_freed_memory

    keep_freed_memory()
    signal.signal(signal.SIGTERM, _terminated)  # as Ctrl-C: say what was finished, resumable
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(_OneLineFormatter())
    logging.basicConfig(level=logging.WARNING, handlers=[handler])
    # a library's Python warning is one `warning:` line too, never a two-line source excerpt;
    # requests silences urllib3's SOCKS notice itself, but a side thread's catch_warnings can
    # restore the filters mid-import and let it through, so it is silenced here, first
    logging.captureWarnings(True)
    warnings.filterwarnings("ignore", message="SOCKS support in urllib3")
    # GDAL's errors reach Python logging through rasterio; a failed write is one line of ours
    logging.getLogger("rasterio").setLevel(logging.CRITICAL)
    try:
        code = app(standalone_mode=False)
    except BathyslamError as err:
        one_line = " ".join(str(err).split())  # a library's message may span lines
        err_console.print(f"error: {one_line}", markup=False, highlight=False, soft_wrap=True)
        sys.exit(2)
    except OSError as err:  # e.g. an output that cannot be written
        where = f"{err.filename}: " if err.filename else ""
        err_console.print(f"error: {where}{err.strerror or err}", markup=False, highlight=False,
                          soft_wrap=True)
        sys.exit(2)
    except click.ClickException as err:
        err.show()
        sys.exit(err.exit_code)
    except click.exceptions.Abort:
        err_console.print("aborted")
        sys.exit(130)
    except KeyboardInterrupt:
        err_console.print("interrupted")
        sys.exit(130)
    sys.exit(code if isinstance(code, int) else 0)

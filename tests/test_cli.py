"""The command line end to end: simulate, info, run, dump-config, errors as one line."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from bathyslam.trajectory_io import read_tum

from conftest import TINY

ROOT = Path(__file__).resolve().parents[1]


def bathyslam(*args: str, cwd: Path = ROOT, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "bathyslam", *args], capture_output=True,
                          text=True, cwd=cwd, env=env)


def tiny_yaml(tmp_path: Path, preset: str = "shallow") -> Path:
    """The shallow demo config on a tiny survey, with short submap windows so it has loops."""
    cfg = yaml.safe_load((ROOT / "configs/synthetic_shallow.yaml").read_text())
    cfg["simulation"].update(TINY[preset])
    cfg["submaps"]["half_window_pings"] = 50
    cfg["pcss"] = {"exclude_recent_pings": 120}
    path = tmp_path / "tiny.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


def test_help_and_version():
    out = bathyslam("--help")
    assert out.returncode == 0
    for command in ("run", "simulate", "info", "dump-config"):
        assert command in out.stdout
    assert bathyslam("--version").stdout.startswith("bathyslam ")
    assert "dump-config" in out.stdout.split("Options")[0]  # the intro points at dump-config
    for command in ("run", "loops", "simulate", "info", "evaluate", "benchmark", "dump-config"):
        text = bathyslam(command, "--help").stdout
        assert "Example: python -m bathyslam " + command in " ".join(text.split()), command
        arguments = text.split("Arguments")[1].split("╰")[0]
        assert len(arguments.split("[required]")[0].split()) > 4, (command, arguments)  # has help


def test_simulate_then_info(tmp_path):
    cfg = tiny_yaml(tmp_path)
    out = bathyslam("simulate", str(cfg), "-o", str(tmp_path / "sim"))
    assert out.returncode == 0, out.stderr
    assert (tmp_path / "sim" / "survey.npz").exists()
    info = bathyslam("info", str(tmp_path / "sim"), "--json")
    assert info.returncode == 0, info.stderr
    summary = json.loads(info.stdout)
    assert summary["pings"] > 100 and summary["soundings"] > 10_000
    assert summary["ground_truth"] is True
    assert set(summary["sensors"]) == {"imu", "dvl", "depth"}
    assert 2 <= summary["depth_range_m"][0] < summary["depth_range_m"][1] <= 20  # spikes included
    table = bathyslam("info", str(tmp_path / "sim"))
    for word in ("pings", "soundings", "duration", "track length", "extent", "depth range",
                 "sensors", "ground truth"):
        assert word in table.stdout


def test_run_writes_every_output_and_evaluate_reproduces_it(tmp_path):
    """The whole run, with open3d and OpenCV unimportable: the main job needs neither."""
    from test_install import blocked_env, read_ply

    env = blocked_env(tmp_path)
    cfg = tiny_yaml(tmp_path)
    run = tmp_path / "run"
    out = bathyslam("run", str(cfg), "-o", str(run), "--view", env=env)
    assert out.returncode == 0, out.stderr
    names, vertices = read_ply(run / "map_after.ply")  # binary PLY written with numpy
    assert names == ["x", "y", "z", "ping", "line", "time", "file", "beam", "withheld"]
    assert np.all(np.diff(vertices["ping"].astype(np.int64)) >= 0)
    report = json.loads((run / "report.json").read_text())
    assert all(report["stages"][s]["status"] == "done" for s in
               ("survey", "navigation", "submaps", "detection", "verification", "graph",
                "mapping", "evaluation", "visualisation"))
    assert report["skipped_stages"] == []
    for name in ("config.yaml", "trajectory_dr.tum", "trajectory_optimized.tum",
                 "trajectory_truth.tum", "loops.csv", "map_before.ply", "map_after.ply",
                 "graph.g2o", "recording.rrd", "map_before_after.png", "pr_curve.png",
                 "navigation_after.csv"):
        assert (run / name).stat().st_size > 0, name
    assert "ATE RMSE" in out.stdout and "map consistency error" in out.stdout
    assert "cli.py" not in out.stdout and "done in" in out.stdout  # no source-path column
    assert "no display here" in out.stderr  # --view on a headless machine says so, no crash
    # TUM: one line per ping at the ping's own time stamp, for every trajectory
    t_dr, dr = read_tum(run / "trajectory_dr.tum")
    t_gt, gt = read_tum(run / "trajectory_truth.tum")
    t_opt, _ = read_tum(run / "trajectory_optimized.tum")
    assert len(t_dr) == report["survey"]["pings"] and np.array_equal(t_dr, t_gt)
    assert np.array_equal(t_dr, t_opt)
    nav = report["evaluation"]["navigation"]
    assert report["stages"]["navigation"]["mode"] == "filter" and 0 < nav["max_drift_pct"] < 5
    assert np.linalg.norm(dr[:, :3, 3] - gt[:, :3, 3], axis=1).max() == pytest.approx(
        nav["max_error_m"], rel=1e-3, abs=1e-3)
    # loops.csv carries the verification of every registered pair
    with open(run / "loops.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    import pyarrow.csv

    from bathyslam.loop_table import HEADER

    table = pyarrow.csv.read_csv(run / "loops.csv")  # strict: every row as wide as the header
    assert table.column_names == HEADER and table.num_rows == len(rows)
    decisions = {r["decision"] for r in rows}
    assert "no loop" in decisions and decisions & {"accepted", "rejected"}  # both row widths
    ver = report["stages"]["verification"]
    assert sum(r["decision"] in ("accepted", "dropped") for r in rows) == ver["accepted"]
    assert sum(r["decision"] in ("accepted", "rejected",
                                 "dropped") for r in rows) == ver["verified"]
    assert all(r["reason"] for r in rows if r["decision"] == "rejected")
    # the recording is a complete .rrd
    rerun_exe = Path(sys.executable).parent / "rerun"
    check = subprocess.run([str(rerun_exe), "rrd", "verify", str(run / "recording.rrd")],
                           capture_output=True, text=True)
    assert check.returncode == 0, check.stderr
    # evaluate recomputes the same numbers from the files
    ev = bathyslam("evaluate", str(run))
    assert ev.returncode == 0, ev.stderr
    metrics = json.loads((run / "evaluation.json").read_text())
    mapping, ev = report["stages"]["mapping"], report["evaluation"]
    assert metrics["optimised"]["ate_rmse_m"] == pytest.approx(ev["optimised"]["ate_rmse_m"],
                                                               abs=1e-4)
    assert metrics["dr"]["ate_rmse_m"] == pytest.approx(ev["dr"]["ate_rmse_m"], abs=1e-4)
    assert metrics["consistency_after"]["consistency_mean_m"] == pytest.approx(
        mapping["after"]["consistency_mean_m"], abs=1e-4)
    assert metrics["loops"]["accepted"] == report["stages"]["graph"]["loops_kept"]


def test_run_without_output_uses_runs_folder(tmp_path):
    cfg = tiny_yaml(tmp_path)
    out = bathyslam("run", str(cfg), "--no-viz", "--set", f"output.root={tmp_path / 'runs'}")
    assert out.returncode == 0, out.stderr
    (run_dir,) = (tmp_path / "runs").iterdir()
    assert run_dir.name.startswith("tiny-")


def test_bad_input_is_one_line_and_exit_2(tmp_path):
    for args in (["info", str(tmp_path / "missing.npz")],
                 ["run", str(tmp_path / "missing.yaml")],
                 ["run", str(ROOT / "configs/antarctica.yaml"), "--set", f"output.root={tmp_path}"],
                 ["simulate", str(ROOT / "configs/synthetic.yaml"), "-o", str(tmp_path),
                  "--set", "simulation.mbes.swath_deg=200"]):
        out = bathyslam(*args)
        assert out.returncode == 2, args
        assert len(out.stderr.strip().splitlines()) == 1, out.stderr
        assert "Traceback" not in out.stderr
    corrupt = tmp_path / "corrupt.npz"
    corrupt.write_bytes(b"PK\x03\x04 not really a zip")
    out = bathyslam("info", str(corrupt))
    assert out.returncode == 2 and "corrupt.npz" in out.stderr


def test_simulate_as_cereal_and_run_the_antarctica_config(tmp_path):
    cfg = tiny_yaml(tmp_path, preset="deep")
    text = cfg.read_text().replace("preset: shallow", "preset: deep")
    cfg.write_text(text)
    out = bathyslam("simulate", str(cfg), "-o", str(tmp_path / "sim"), "--format", "auvlib",
                    "--set", "simulation.fixes.gnss=true")
    assert out.returncode == 0, out.stderr
    cereal = tmp_path / "sim" / "tiny.cereal"
    info = json.loads(bathyslam("info", str(cereal), "--json").stdout)
    assert info["provided_navigation"] and not info["ground_truth"]
    assert info["start_time_s"] > 1.5e9  # POSIX time stamps, as in real files
    run = bathyslam("run", str(ROOT / "configs/antarctica.yaml"), "-o", str(tmp_path / "run"),
                    "--no-viz", "--set", f"dataset.path={cereal}",
                    "--set", f"dataset.truth={tmp_path / 'sim' / 'truth'}",
                    "--set", f"dataset.fixes={tmp_path / 'sim' / 'fixes.csv'}")
    assert run.returncode == 0, run.stderr
    report = json.loads((tmp_path / "run" / "report.json").read_text())
    # the surface GNSS fixes at both ends, on the file's clock: the end one pulls the track in
    start, end = report["stages"]["graph"]["fixes"]
    assert start["keyframe"] == 0 and end["residual_m"] < end["residual_dr_m"]
    assert all(f["kept"] and f["residual_m"] < 4 * f["sigma_m"] for f in (start, end))
    nav = report["evaluation"]["navigation"]
    assert report["stages"]["navigation"]["mode"] == "provided" and report["survey"]["ground_truth"]
    # the file's navigation is the simulator's dead reckoning: it drifted from the truth
    assert 0.0 < nav["max_drift_pct"] < 5.0
    t_dr, _ = read_tum(tmp_path / "run" / "trajectory_dr.tum")
    assert t_dr[0] == pytest.approx(info["start_time_s"], abs=1e-6)


def test_info_on_table_and_seaward_folders(tmp_path):
    out = subprocess.run([sys.executable, str(ROOT / "examples/table_survey.py"),
                          str(tmp_path / "table")], capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    assert "12,800" in out.stdout
    from bathyslam.io import open_path
    from bathyslam.io.seaward import write_seaward

    s = open_path(tmp_path / "table")
    write_seaward(tmp_path / "site", s, s.provided_poses)
    info = json.loads(bathyslam("info", str(tmp_path / "site"), "--json").stdout)
    assert info["pings"] == 200 and info["soundings"] == 12_800
    broken = bathyslam("info", str(tmp_path / "nothing_here.cereal"))
    assert broken.returncode == 2 and "file not found" in broken.stderr


def test_a_survey_without_pings_is_a_clear_error(tmp_path):
    from bathyslam.io.auvlib import write_auvlib

    path = write_auvlib(tmp_path / "empty.cereal", np.zeros(0), np.zeros((0, 4, 4)),
                        np.zeros((0, 3)), np.zeros(1, dtype=np.int64))
    out = bathyslam("run", str(ROOT / "configs/antarctica.yaml"), "-o", str(tmp_path / "run"),
                    "--set", f"dataset.path={path}")
    assert out.returncode == 2 and "needs at least 2" in out.stderr
    assert "Traceback" not in out.stderr


def test_evaluate_rejects_what_is_not_a_run(tmp_path):
    out = bathyslam("evaluate", str(tmp_path))
    assert out.returncode == 2 and "no manifest.json (not a finished bathyslam run" in out.stderr
    from bathyslam.errors import BathyslamError
    from bathyslam.evaluation.run import loop_metrics

    (tmp_path / "loops.csv").write_text("garbage\n1\n")
    with pytest.raises(BathyslamError, match="not a bathyslam loops.csv"):
        loop_metrics(tmp_path / "loops.csv", 100.0)


@pytest.mark.parametrize("case", ["two pings", "all pings empty", "min_points above every crop"])
def test_a_survey_without_keyframes_still_writes_its_products(tmp_path, case):
    """Too short or too sparse for keyframes: the run finishes with the DR map and says why."""
    from bathyslam.geometry import make_poses
    from bathyslam.io.auvlib import write_auvlib

    n = 2 if case == "two pings" else 40
    poses = make_poses(np.repeat(np.eye(3)[None], n, axis=0),
                       np.column_stack([np.arange(n) * 2.0, np.zeros(n), np.full(n, -5.0)]))
    beams = 0 if case == "all pings empty" else 32
    rng = np.random.default_rng(0)
    soundings = np.column_stack([rng.normal(size=n * beams), rng.uniform(-20, 20, n * beams),
                                 np.full(n * beams, -30.0)])
    path = write_auvlib(tmp_path / "short.cereal", 1.6e9 + np.arange(n) * 0.5, poses, soundings,
                        np.arange(n + 1, dtype=np.int64) * beams)
    args = ["--set", f"dataset.path={path}"]
    if case == "min_points above every crop":
        args += ["--set", "submaps.min_points=100000"]
    out = bathyslam("run", str(ROOT / "configs/antarctica.yaml"), "-o", str(tmp_path / "run"),
                    "--no-viz", *args)
    if case == "all pings empty":  # nothing to map at all: one line, exit 2
        assert out.returncode == 2
        assert out.stderr.strip().splitlines() == [
            "error: auvlib short.cereal: none of its 40 pings has a sounding; nothing to map"]
        return
    assert out.returncode == 0, out.stderr
    report = json.loads((tmp_path / "run" / "report.json").read_text())
    assert report["stages"]["submaps"]["keyframes"] < 2
    assert "no loops" in out.stdout
    t_dr, dr = read_tum(tmp_path / "run" / "trajectory_dr.tum")
    t_opt, opt = read_tum(tmp_path / "run" / "trajectory_optimized.tum")
    assert len(t_dr) == n and np.allclose(dr, opt)  # nothing to correct: the DR trajectory


WARNS = ("import sys, threading, warnings\n"
         "from bathyslam import cli\n"
         "@cli.app.command('warn')\n"
         "def warn() -> None:\n"
         "    warnings.warn('a library\\nsays this on two lines', UserWarning)\n"
         "    warnings.warn('SOCKS support in urllib3 requires ...', Warning)\n"
         "sys.argv = ['bathyslam', 'warn']\n"
         "cli.main()\n")


def test_a_library_warning_is_one_line_and_urllib3s_socks_notice_none():
    """A Python warning from any library is one `warning:` line (never the source excerpt
    below it); the SOCKS notice that requests means to hide, and a thread's catch_warnings
    can let through, is not printed at all."""
    out = subprocess.run([sys.executable, "-c", WARNS], capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("warning: ") and "two lines" in lines[0], lines

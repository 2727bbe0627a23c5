"""Hostile conditions: a full disk (RLIMIT_FSIZE in a subprocess) must fail one line, exit 2,
never hang, and leave the earlier run's outputs whole."""

from __future__ import annotations

import hashlib
import subprocess
import sys
from pathlib import Path

import pytest

from test_cli import ROOT, bathyslam, tiny_yaml

LIMITED = ("import resource, runpy, sys\n"
           "resource.setrlimit(resource.RLIMIT_FSIZE, (int(sys.argv[1]), int(sys.argv[1])))\n"
           "sys.argv = ['bathyslam', *sys.argv[2:]]\n"
           "runpy.run_module('bathyslam', run_name='__main__')\n")


def digests(folder: Path) -> dict[str, str]:
    return {p.name: hashlib.sha1(p.read_bytes()).hexdigest() for p in folder.iterdir() if p.is_file()}


@pytest.fixture(scope="module")
def earlier_run(tmp_path_factory):
    """A finished run of the tiny survey; no keyframes (min_points above every crop), so it
    skips loop search but writes every map, which is all these tests need (and fast)."""
    tmp = tmp_path_factory.mktemp("hostile")
    cfg = tiny_yaml(tmp)
    cfg.write_text(cfg.read_text().replace("submaps:", "submaps:\n  min_points: 10000000", 1))
    out = bathyslam("run", str(cfg), "-o", str(tmp / "run"))
    assert out.returncode == 0, out.stderr
    return cfg, tmp / "run"


@pytest.mark.parametrize("viz", [False, True], ids=["no-viz", "with recording"])
def test_a_full_disk_fails_in_one_line_and_keeps_the_earlier_run(earlier_run, viz):
    cfg, run = earlier_run
    before = digests(run)
    for name in ("map_before.ply", "recording.rrd"):
        assert (run / name).stat().st_size > 1_000_000, name  # larger than the limit below
    # with the recording, no PLY: the recording is then the first file over the limit
    args = ["run", str(cfg), "-o", str(run),
            *(["--set", "mapping.write_ply=false"] if viz else ["--no-viz"])]
    out = subprocess.run([sys.executable, "-c", LIMITED, "1000000", *args], capture_output=True,
                         text=True, cwd=ROOT, timeout=300)  # a hang fails here
    assert out.returncode == 2, out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "File too large" in lines[0] and "Traceback" not in out.stderr
    after = digests(run)
    for name in ("map_before.ply", "map_after.ply", "recording.rrd"):
        assert after[name] == before[name], name  # the earlier outputs are whole
    assert not list(run.glob(".*tmp*"))


BOMB = "a: &a [x, x, x, x, x, x, x, x, x]\n" + "".join(
    f"{n}: &{n} [{', '.join(['*' + p] * 9)}]\n" for p, n in zip("abcde", "bcdef")) + "seed: *f\n"


@pytest.mark.parametrize("override, fragment", [
    ("pcss.score_threshold=.nan", "pcss.score_threshold: Input should be a finite number"),
    ("submaps.crop_half_size_m=.inf", "submaps.crop_half_size_m: Input should be a finite number"),
    ("simulation.terrain.depth_limits_m=[-10, -100]", "range must be [low, high]"),
    ("verification.correspondence_schedule=[-1]", "correspondence_schedule.0: Input should be greater"),
    ("compute.workers=10000", "compute.workers: Input should be less than or equal to 1024"),
])
def test_absurd_config_values_are_one_line(override, fragment):
    out = bathyslam("dump-config", str(ROOT / "configs/synthetic.yaml"), "--set", override)
    assert out.returncode == 2 and fragment in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize("text, fragment", [
    (BOMB.encode(), "seed: Input should be a valid integer (got [[[...]"),
    (b"seed: 1\n\xff\xfe: x\n", "not UTF-8 text (byte 8)"),
], ids=["yaml alias bomb", "not utf-8"])
def test_hostile_config_files_are_one_short_line(tmp_path, text, fragment):
    path = tmp_path / "hostile.yaml"
    path.write_bytes(text)
    out = bathyslam("dump-config", str(path))
    assert out.returncode == 2 and fragment in out.stderr and "Traceback" not in out.stderr
    assert len(out.stderr) < 400  # the value is cut, not printed whole (it expands to 59,049 items)

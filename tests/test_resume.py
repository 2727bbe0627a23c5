"""`run --resume`: a run killed (SIGKILL) or interrupted (SIGINT) at a stage continues from
what it had finished and ends with the outputs of an uninterrupted run, bit for bit; the
folder holds the earlier run, whole, until the new one is complete."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from test_cli import ROOT, bathyslam, tiny_yaml

TIMINGS = ("seconds", "feature_seconds", "seconds_per_loop", "run_dir")


def _untimed(x):
    """The report without what differs between any two runs (timings, the folder's name)."""
    if isinstance(x, dict):
        return {k: _untimed(v) for k, v in x.items() if k not in TIMINGS}
    if isinstance(x, list):
        return [_untimed(v) for v in x]
    return x


def _files(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha1(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*"))
            if p.is_file() and p.parts[len(folder.parts)] != "cache"}


def assert_same_run(run: Path, ref: Path) -> None:
    a, b = _files(run), _files(ref)
    assert set(a) == set(b)
    for name in set(a) - {"report.json", "manifest.json"}:
        assert a[name] == b[name], name
    rep = [_untimed(json.loads((f / "report.json").read_text())) for f in (run, ref)]
    assert rep[0] == rep[1]


def _default_sigint() -> None:
    # a shell without job control starts background jobs with SIGINT ignored, and Python
    # then leaves it ignored: give the run the terminal's default, as Ctrl-C would find it
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _start(cfg: Path, out: Path, *extra: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "bathyslam", "run", str(cfg), "-o", str(out),
                             "--no-viz", *extra], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, preexec_fn=_default_sigint)


def _stop_when(proc: subprocess.Popen, ready, sig: int) -> tuple[str, str]:
    """Send `sig` once `ready()` holds (the run has reached the stage); its output."""
    deadline = time.monotonic() + 240
    while not ready():
        assert proc.poll() is None, f"the run ended before the stage: {proc.stderr.read()}"
        assert time.monotonic() < deadline, "the run never reached the stage"
        time.sleep(0.01)
    os.kill(proc.pid, sig)
    return proc.communicate(timeout=120)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("resume")
    cfg = tiny_yaml(tmp)
    out = bathyslam("run", str(cfg), "-o", str(tmp / "ref"), "--no-viz")
    assert out.returncode == 0, out.stderr
    return cfg, tmp / "ref"


def _staging(out: Path) -> Path:
    return out.parent / f".{out.name}.staging"


STOPS = {  # where to stop the run: a condition on its staging folder
    "feature maps": lambda s: len(list((s / "cache" / "features").glob("*.npz"))) >= 3,
    "loop windows": lambda s: (s / "state" / "loops" / "window-000001.npz").exists(),
    "mapping": lambda s: (s / "trajectory_optimized.tum").exists(),
}


def test_a_run_killed_in_its_feature_maps_resumes_to_the_uninterrupted_outputs(reference, tmp_path):
    cfg, ref = reference
    out = tmp_path / "run"
    _stop_when(_start(cfg, out), lambda: STOPS["feature maps"](_staging(out)), signal.SIGKILL)
    assert not out.exists()  # nothing half-written where the run goes
    ev = bathyslam("evaluate", str(out))
    assert ev.returncode == 2 and "its run did not finish: resume it" in ev.stderr
    resumed = bathyslam("run", str(cfg), "-o", str(out), "--no-viz", "--resume")
    assert resumed.returncode == 0, resumed.stderr
    assert_same_run(out, ref)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]  # staging and lock gone


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_an_interrupt_says_what_was_done_and_how_to_resume(reference, tmp_path, sig):
    """Ctrl-C, or a SIGTERM (a batch system's stop; once it printed nothing)."""
    cfg, ref = reference
    out = tmp_path / "run"
    proc = _start(cfg, out)
    _, err = _stop_when(proc, lambda: STOPS["loop windows"](_staging(out)), sig)
    assert proc.returncode == 130
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    assert "interrupted during detection (finished: survey, navigation, submaps)" in lines[0]
    assert f"-o {out} --no-viz --resume" in lines[0]
    resumed = bathyslam("run", str(cfg), "-o", str(out), "--no-viz", "--resume")
    assert resumed.returncode == 0, resumed.stderr
    assert_same_run(out, ref)


def test_a_run_killed_in_mapping_leaves_the_earlier_run_whole_and_resumes_with_its_config(
        reference, tmp_path):
    import shutil

    cfg, ref = reference
    out = tmp_path / "run"
    shutil.copytree(ref, out)  # an earlier run in the folder
    (out / "loops.csv").write_text("the earlier run's\n")  # so a mix would show
    before = _files(out)
    _stop_when(_start(cfg, out), lambda: STOPS["mapping"](_staging(out)), signal.SIGKILL)
    assert _files(out) == before  # the earlier run, whole and alone
    wrong = bathyslam("run", str(cfg), "-o", str(out), "--no-viz", "--resume",
                      "--set", "mapping.write_laz=false")
    assert wrong.returncode == 2 and "the unfinished run has another config" in wrong.stderr
    resumed = bathyslam("run", str(cfg), "-o", str(out), "--no-viz", "--resume")
    assert resumed.returncode == 0, resumed.stderr
    assert_same_run(out, ref)  # the new run, bit for bit, nothing of the earlier one
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]


def test_a_second_run_into_the_same_folder_is_refused_in_one_line(reference, tmp_path):
    cfg, _ = reference
    out = tmp_path / "run"
    first = _start(cfg, out)
    lock = tmp_path / ".run.lock"
    deadline = time.monotonic() + 60
    while not lock.exists() and time.monotonic() < deadline:
        time.sleep(0.01)
    second = bathyslam("run", str(cfg), "-o", str(out), "--no-viz")
    first.kill()
    first.communicate()
    assert second.returncode == 2
    assert len(second.stderr.strip().splitlines()) == 1
    assert "another bathyslam process is writing into this folder" in second.stderr

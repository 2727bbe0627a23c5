"""Hostile conditions: a full disk (RLIMIT_FSIZE in a subprocess) must fail one line, exit 2,
never hang, and leave the earlier run's outputs whole."""

from __future__ import annotations

import hashlib
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from real_files import REAL, needs_real
from test_cli import ROOT, bathyslam, tiny_yaml

LIMITED = ("import resource, runpy, sys\n"
           "resource.setrlimit(resource.RLIMIT_FSIZE, (int(sys.argv[1]), int(sys.argv[1])))\n"
           "sys.argv = ['bathyslam', *sys.argv[2:]]\n"
           "runpy.run_module('bathyslam', run_name='__main__')\n")


def digests(folder: Path) -> dict[str, str]:
    return {p.name: hashlib.sha1(p.read_bytes()).hexdigest() for p in folder.iterdir()
            if p.is_file()}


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
    lines = [x for x in out.stderr.strip().splitlines() if not x.startswith("warning: ")]
    assert len(lines) == 1 and "File too large" in lines[0] and "Traceback" not in out.stderr
    after = digests(run)
    for name in ("map_before.ply", "map_after.ply", "recording.rrd"):
        assert after[name] == before[name], name  # the earlier outputs are whole
    assert not list(run.glob(".*tmp*"))


BOMB = "a: &a [x, x, x, x, x, x, x, x, x]\n" + "".join(
    f"{n}: &{n} [{', '.join(['*' + p] * 9)}]\n" for p, n in zip("abcde", "bcdef")) + "seed: *f\n"


@pytest.mark.parametrize("override, fragment", [
    ("pcss.score_threshold=.nan", "pcss.score_threshold: Input should be a finite number"),
    ("submaps.crop_half_size_m=.inf", "submaps.crop_half_size_m: Value error, expected auto or a "
                                      "finite number of metres > 0 (got inf)"),
    ("simulation.terrain.depth_limits_m=[-10, -100]", "range must be [low, high]"),
    ("verification.correspondence_schedule=[-1]",
     "correspondence_schedule.0: Input should be greater"),
    ("verification.voxel_schedule=[0.02]", "need one entry per ICP round each (lengths 2, 1, 2)"),
    ("verification.voxel_frac=0.02",
     "verification.voxel_frac: replaced by verification.voxel_schedule"),
    ("verification.coarse_overlap_slack=0.1", "replaced by verification.overlap_slack"),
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


NULL = object()  # a change returning it writes JSON null as the meta


def _npz_variant(tmp_path: Path, survey, change) -> Path:
    """The survey written as .npz with `change(arrays, meta)` applied; a change may return a
    new meta (NULL for JSON null)."""
    import json


    from bathyslam.io.native import FORMAT_NAME, FORMAT_VERSION, survey_arrays, write_npz_atomic

    arrays = {k: v.copy() for k, v in survey_arrays(survey).items()}
    meta = dict(survey.meta, format=FORMAT_NAME, version=FORMAT_VERSION)
    new_meta = change(arrays, meta)
    meta = meta if new_meta is None else None if new_meta is NULL else new_meta
    arrays["meta"] = np.array(json.dumps(meta))
    path = tmp_path / "hostile.npz"
    write_npz_atomic(path, arrays)
    return path


NPZ_CASES = {  # what was a traceback (issue: hostile files), and the one line it is now
    "meta is a list": (lambda a, m: [1, 2], "'meta' member is not a JSON object"),
    "meta is null": (lambda a, m: NULL, "'meta' member is not a JSON object"),
    "float offsets": (lambda a, m: a.update(ping_offsets=a["ping_offsets"].astype(float)),
                      "ping_offsets must be integers, got float64"),
    "int soundings": (lambda a, m: a.update(soundings=a["soundings"].astype("i4")),
                      "soundings must be real numbers, got int32"),
    "bool soundings": (lambda a, m: a.update(soundings=a["soundings"] > 0),
                       "soundings must be real numbers, got bool"),
    "complex soundings": (lambda a, m: a.update(soundings=a["soundings"].astype(complex)),
                          "soundings must be real numbers, got complex128"),
    "IMU arrays of different lengths": (lambda a,
                                        m: a.update(**{"imu.gyro_rps": a["imu.gyro_rps"][:-3]}),
                                        "imu.gyro_rps has shape"),
    "reversed DVL times": (lambda a, m: a.update(**{"dvl.t_s": a["dvl.t_s"][::-1].copy()}),
                           "dvl.t_s goes back in time at sample 1"),
    "NaN depth time": (lambda a, m: a["depth.t_s"].__setitem__(5, float("nan")),
                       "depth.t_s contains NaN or inf"),
}


@pytest.mark.parametrize("case", sorted(NPZ_CASES))
def test_hostile_npz_surveys_are_one_line(tmp_path, tiny_deep, case):
    change, fragment = NPZ_CASES[case]
    out = bathyslam("info", str(_npz_variant(tmp_path, tiny_deep.survey, change)))
    assert out.returncode == 2, out.stdout
    assert len(out.stderr.strip().splitlines()) == 1 and fragment in out.stderr, out.stderr


def test_non_rotation_and_far_poses_are_one_line_and_a_far_sounding_is_dropped(tmp_path, tiny_deep):

    from bathyslam.errors import SurveyFormatError
    from bathyslam.io import drop_far_soundings
    from bathyslam.survey import Survey

    s = tiny_deep.survey
    poses = tiny_deep.truth.poses.copy()
    poses[3, :3, :3] *= 2.0
    with pytest.raises(SurveyFormatError, match="ping 3 has no rotation"):
        Survey(ping_time_s=s.ping_time_s, soundings=s.soundings, ping_offsets=s.ping_offsets,
               provided_poses=poses)
    poses = tiny_deep.truth.poses.copy()
    poses[7, 0, 3] = 1e300
    with pytest.raises(SurveyFormatError, match="ping 7 lies 1e\\+300 m out"):
        Survey(ping_time_s=s.ping_time_s, soundings=s.soundings, ping_offsets=s.ping_offsets,
               provided_poses=poses)
    far = s.soundings.copy()
    far[5, 0] = 1e9  # one sounding 1e9 m away: was a 183 GiB grid
    kept = drop_far_soundings(Survey(ping_time_s=s.ping_time_s, soundings=far,
                                     ping_offsets=s.ping_offsets, meta={"dropped": {}}))
    assert kept.n_soundings == s.n_soundings - 1 and kept.meta["dropped"]["beyond_15_km"] == 1
    assert np.array_equal(kept.soundings, np.delete(far, 5, axis=0))


@pytest.mark.parametrize("case, fragment", [
    ("empty soundings.csv", "soundings.csv: empty file"),
    ("empty navigation.csv", "navigation.csv: empty file"),
    ("text column in parquet", "navigation.parquet: column x_m is not numeric"),
    ("header not in UTF-8", "navigation.csv: not a readable CSV table ('utf-8' codec"),
])
def test_hostile_tables_are_one_line(tmp_path, case, fragment):
    import pyarrow as pa
    import pyarrow.csv
    import pyarrow.parquet

    made = subprocess.run([sys.executable, str(ROOT / "examples/table_survey.py"),
                           str(tmp_path / "t")],
                          capture_output=True, text=True, cwd=ROOT)
    assert made.returncode == 0, made.stderr
    folder = tmp_path / "t"
    if case == "empty soundings.csv":
        (folder / "soundings.csv").write_text("")
    elif case == "empty navigation.csv":
        (folder / "navigation.csv").write_text("")
    elif case == "header not in UTF-8":  # hypothesis found it: pyarrow decodes names lazily
        raw = (folder / "navigation.csv").read_bytes()
        (folder / "navigation.csv").write_bytes(b"\x80" + raw[1:])
    else:
        table = pyarrow.csv.read_csv(folder / "navigation.csv")
        table = table.set_column(1, "x_m", pa.array(["a"] * table.num_rows))
        pyarrow.parquet.write_table(table, folder / "navigation.parquet")
        (folder / "navigation.csv").unlink()
    out = bathyslam("info", str(folder))
    assert out.returncode == 2 and fragment in out.stderr, out.stderr
    assert len(out.stderr.strip().splitlines()) == 1


@settings(max_examples=40, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_damaged_npz_and_table_files_never_raise_anything_else(tmp_path, tiny_deep, data):
    """Truncations and byte flips of a bathyslam .npz and of a table survey's CSV files."""

    from bathyslam.errors import BathyslamError
    from bathyslam.io import open_path
    from bathyslam.io.native import write_survey
    from bathyslam.io.table import write_table

    small = tiny_deep.survey.ping_subset(np.arange(30))
    kind = data.draw(st.sampled_from(["npz", "navigation.csv", "soundings.csv"]))
    if kind == "npz":
        path = write_survey(small, tmp_path / "s.npz")
    else:
        folder = tmp_path / "table"
        write_table(folder, small, tiny_deep.truth.poses[:30])
        path = folder / kind
    raw = path.read_bytes()
    cut = data.draw(st.integers(0, len(raw)))
    damaged = bytearray(raw[:cut])
    for where, value in data.draw(st.lists(st.tuples(st.integers(0, 10**6), st.integers(0, 255)),
                                           max_size=4)):
        if damaged:
            damaged[where % len(damaged)] = value
    path.write_bytes(bytes(damaged))
    try:
        open_path(path if kind == "npz" else path.parent)
    except BathyslamError as err:
        assert "\n" not in str(err)


def test_kill_9_of_a_run_takes_its_pool_workers_with_it(tmp_path):
    """The workers ask for SIGKILL when their parent dies (they lived on for minutes)."""
    import os
    import signal
    import time

    code = ("import time\nfrom bathyslam.compute import executor\nfrom bathyslam.config import "
            "ComputeConfig\nwith executor(ComputeConfig(workers=2)) as pool:\n"
            "    pool.map(time.sleep, [60, 60])\n")
    proc = subprocess.Popen([sys.executable, "-c", code], cwd=ROOT)
    children = []
    for _ in range(100):  # wait until both workers run
        time.sleep(0.1)
        children = [int(p) for p in subprocess.run(["pgrep", "-P", str(proc.pid)],
                                                   capture_output=True, text=True).stdout.split()]
        if len(children) >= 2:
            break
    assert len(children) >= 2
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    time.sleep(1.0)
    alive = [c for c in children if os.path.exists(f"/proc/{c}") and
             "Z" not in open(f"/proc/{c}/stat").read().split()[2]]
    assert alive == []


@pytest.mark.parametrize("damage, fragment", [
    ("zero quaternion", "trajectory_optimized.tum: line 3: zero quaternion"),
    ("garbled loops.csv", "loops.csv: line 2: the row is not as wide as the header"),
    ("non-numeric loops.csv", "loops.csv: line 2: true_pose_error_m is not a number"),
])
def test_evaluate_on_damaged_run_files_is_one_line(earlier_run, tmp_path, damage, fragment):
    import shutil

    _, run = earlier_run
    copy = tmp_path / "run"
    shutil.copytree(run, copy)
    if damage == "zero quaternion":
        lines = (copy / "trajectory_optimized.tum").read_text().splitlines()
        lines[2] = " ".join(lines[2].split()[:4] + ["0", "0", "0", "0"])
        (copy / "trajectory_optimized.tum").write_text("\n".join(lines) + "\n")
    else:
        lines = (copy / "loops.csv").read_text().splitlines()
        header = lines[0].split(",")
        row = ["1"] * len(header)
        if damage == "garbled loops.csv":
            row = row[:5]
        else:
            row[header.index("true_pose_error_m")] = "abc"
        (copy / "loops.csv").write_text("\n".join([lines[0], ",".join(row)]) + "\n")
    from bathyslam.errors import BathyslamError
    from bathyslam.evaluation.run import evaluate_run

    with pytest.raises(BathyslamError, match=fragment.replace(".", r"\.")) as err:
        evaluate_run(copy)  # in process: the CLI prints any BathyslamError as one line
    assert "\n" not in str(err.value)


def test_benchmark_on_a_survey_without_revisits_is_one_line(tmp_path):
    out = bathyslam("benchmark", str(tiny_yaml(tmp_path)), "--quick", "-o", str(tmp_path / "b"),
                    "--set", "pcss.exclude_recent_pings=100000")
    assert out.returncode == 2 and "nothing to benchmark: tiny: no revisit" in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1


def test_an_npz_member_claiming_2_to_the_40_rows_is_one_line(tmp_path):
    """The header is read before the data: it asked numpy for 24 TiB (MemoryError)."""
    import zipfile

    from numpy.lib import format as npy

    from bathyslam.errors import SurveyFormatError
    from bathyslam.io.native import read_survey

    path = tmp_path / "survey.npz"
    with zipfile.ZipFile(path, "w") as z, z.open("soundings.npy", "w") as fh:
        npy.write_array_header_1_0(fh, {"descr": "<f8", "fortran_order": False,
                                        "shape": (2 ** 40, 3)})
        fh.write(np.zeros(3).tobytes())
    with pytest.raises(SurveyFormatError) as err:
        read_survey(path)
    assert "survey.npz" in str(err.value) and "\n" not in str(err.value)


def test_outputs_never_follow_a_planted_temporary_name(tmp_path):
    """Temporary names are random and created exclusively: a symlink planted where an old,
    predictable name would be is left alone, and so is what it points to."""
    from bathyslam.outputs import write_text

    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    for guess in (".report.tmp.json", ".report.json.tmp", "report.json.tmp"):
        (tmp_path / guess).symlink_to(victim)
    write_text(tmp_path / "report.json", "{}")
    assert victim.read_text() == "precious"
    report = tmp_path / "report.json"
    assert report.read_text() == "{}" and not report.is_symlink()
    names = set()
    from bathyslam.outputs import atomic_path

    for _ in range(20):
        with atomic_path(tmp_path / "x.ply") as tmp:
            names.add(tmp.name)
            tmp.write_text("x")
    assert len(names) == 20  # never the same name twice


@pytest.mark.parametrize("where", ["the survey file", "a file of a survey folder"])
def test_a_fifo_is_refused_not_read_forever(tmp_path, where):
    """`info` on a FIFO named f.npz, or a Seaward folder whose odom.csv is one, blocked
    forever; now one line and exit 2."""
    import os

    if where == "the survey file":
        path = tmp_path / "f.npz"
        os.mkfifo(path)
        target = path
    else:
        target = tmp_path / "site"
        (target / "pcds").mkdir(parents=True)
        os.mkfifo(target / "odom.csv")
        path = target / "odom.csv"
    out = bathyslam("info", str(target))
    assert out.returncode == 2
    assert out.stderr.strip() == (f"error: {path}: not a regular file (a FIFO, socket or "
                                  "device); survey files must be plain files")


def _all_datagrams(raw: bytes) -> list[tuple[int, int]]:
    """(start, end) of every datagram of a little-endian Kongsberg .all file."""
    out, offset = [], 0
    while offset + 4 <= len(raw):
        end = offset + 4 + int.from_bytes(raw[offset:offset + 4], "little")
        out.append((offset, end))
        offset = end
    return out


def _datagram(head: bytes, body: bytes) -> bytes:
    """A little-endian .all datagram: the 16 header bytes after STX, a body, ETX and the
    checksum of the bytes between STX and ETX."""
    inner = head + body
    length = 1 + len(inner) + 3
    return (length.to_bytes(4, "little") + b"\x02" + inner + b"\x03"
            + (sum(inner) & 0xFFFF).to_bytes(2, "little"))


@needs_real
@pytest.mark.parametrize("case", ["P body of 4 bytes", "P body empty", "X body of 9 bytes",
                                  "a fix 150 deg away"])
def test_short_or_absurd_all_datagrams_are_one_line(tmp_path, case):
    """Datagrams with valid checksums but a body shorter than its header, or a fix moved by
    150 deg (once ValueError, IndexError, a 1.69 TiB allocation)."""
    raw = (REAL / "0077_20221109_123655_Belgica.all").read_bytes()
    kinds = {chr(raw[a + 5]): (a, b) for a, b in reversed(_all_datagrams(raw))}
    a, b = kinds["X" if case.startswith("X") else "P"]
    head, body = raw[a + 5:a + 21], raw[a + 21:b - 3]
    if case == "a fix 150 deg away":
        lon = int.from_bytes(body[4:8], "little", signed=True) + 150 * 10**7
        body = body[:4] + lon.to_bytes(4, "little", signed=True) + body[8:]
        fragment = "m/s): a damaged fix"
    else:
        body = body[:{"P body of 4 bytes": 4, "P body empty": 0, "X body of 9 bytes": 9}[case]]
        fragment = "header: damaged"
    path = tmp_path / "line.all"
    path.write_bytes(raw[:a] + _datagram(head, body) + raw[b:])
    out = bathyslam("info", str(path))
    assert out.returncode == 2 and len(out.stderr.strip().splitlines()) == 1, out.stderr
    assert fragment in out.stderr


@needs_real
def test_a_file_name_with_glob_characters_is_read_as_named(tmp_path):
    """`info "glob/line[1].all"` beside glob/line1.all read line1.all; alone, "matches no
    file" although it exists."""
    import shutil

    src = REAL / "0077_20221109_123655_Belgica.all"
    shutil.copy(src, tmp_path / "line[1].all")
    out = bathyslam("info", str(tmp_path / "line[1].all"), "--json")
    assert out.returncode == 0 and "line[1]" in out.stdout, out.stderr
    (tmp_path / "line1.all").write_bytes(b"not the one")
    out = bathyslam("info", str(tmp_path / "line[1].all"), "--json")
    assert out.returncode == 0 and "line[1]" in out.stdout, out.stderr


@needs_real
def test_files_from_two_regions_are_not_merged(tmp_path):
    """An XTF from San Francisco beside a GSF from the Marshall Islands: once one 9,313 km
    survey and an 877 TiB allocation; now one line naming the file."""
    import shutil

    for name in ("0009_150708_R2Testing_0001.xtf", "GSF3_08_test_file.gsf"):
        shutil.copy(REAL / name, tmp_path / name)
    out = bathyslam("info", str(tmp_path))
    assert out.returncode == 2 and "km from" in out.stderr and "not one survey" in out.stderr


@needs_real
@pytest.mark.parametrize("case", ["76 bytes overwritten", "100 bytes short"])
def test_a_damaged_xtf_is_named_not_read_in_part(tmp_path, case):
    """76 bytes overwritten inside a packet once gave 130 of 923 pings and exit 0 (pyxtf
    stops quietly); a file 100 bytes short was accepted. The packets' framing names them."""
    raw = bytearray((REAL / "0009_150708_R2Testing_0001.xtf").read_bytes())
    offset, starts = 1024, []
    while offset < len(raw):
        starts.append(offset)
        offset += int.from_bytes(raw[offset + 10:offset + 14], "little")
    if case == "76 bytes overwritten":
        at = starts[1000] - 30
        raw[at:at + 76] = bytes(76)
        fragment = f"byte {starts[1000]}: not an XTF packet"
    else:
        raw = raw[:-100]
        fragment = "bytes runs past the end of the file"
    path = tmp_path / "line.xtf"
    path.write_bytes(bytes(raw))
    out = bathyslam("info", str(path))
    assert out.returncode == 2 and fragment in out.stderr, out.stderr


@needs_real
def test_export_reads_only_what_the_run_wrote_and_names_what_is_wrong(tmp_path):
    """A NaN in map_after.ply, a report.json of {"stages": 5}: once tracebacks; and export
    never checked the manifest's SHA-1s. Each is now one line, exit 2."""
    import json


    from bathyslam.io.ply import read_ply, write_ply

    cfg = tmp_path / "only.yaml"
    cfg.write_text(f"dataset:\n  path: {REAL / '0009_150708_R2Testing_0001.xtf'}\n")
    run = tmp_path / "run"
    assert bathyslam("run", str(cfg), "-o", str(run), "--no-viz").returncode == 0

    def rehash(name):  # as if the run had written it so
        manifest = json.loads((run / "manifest.json").read_text())
        data = (run / name).read_bytes()
        manifest["files"][name] = {"bytes": len(data), "sha1": hashlib.sha1(data).hexdigest()}
        (run / "manifest.json").write_text(json.dumps(manifest))

    ply = read_ply(run / "map_after.ply")
    fields = {k: np.array(v) for k, v in ply.items() if k not in "xyz"}
    points = np.column_stack([ply["x"], ply["y"], ply["z"]])
    points[7, 2] = np.nan
    write_ply(run / "map_after.ply", points, **fields)
    out = bathyslam("export", str(run))
    assert out.returncode == 2 and "map_after.ply: changed since the run wrote it" in out.stderr
    rehash("map_after.ply")
    out = bathyslam("export", str(run))
    assert out.returncode == 2 and "1 vertices are not finite (the first is vertex 7)" in out.stderr
    (run / "report.json").write_text('{"stages": 5}')
    rehash("report.json")
    out = bathyslam("export", str(run))
    assert out.returncode == 2 and "not a finished bathyslam run" in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize("override, fragment", [
    ("simulation.scale=1e300", "simulation.scale: Input should be less than or equal to 1000"),
    ("simulation.mbes.ping_rate_hz=1e300",
     "ping_rate_hz: Input should be less than or equal to 1000"),
    ("simulation.sensors.imu_rate_hz=1e9",
     "imu_rate_hz: Input should be less than or equal to 10000"),
    ("simulation.trajectory.line_length_m=1e300", "line_length_m: Input should be less than"),
    ("mapping.cell_frac=1e-300",
     "mapping.cell_frac: Input should be greater than or equal to 0.001"),
    ("seed=" + "9" * 30, "seed: Input should be less than 9223372036854775808"),
    ("seed=" + "9" * 5000, "not a value a config can hold"),
])
def test_physical_bounds_on_config_values(override, fragment):
    """Values that once asked for 1.33 TiB, overflowed or recursed (row 15) are refused."""
    from bathyslam.config import ConfigError, load_config

    with pytest.raises(ConfigError, match=re.escape(fragment)):
        load_config(ROOT / "configs/synthetic.yaml", [override])


@pytest.mark.parametrize("text", ["a: " + "[" * 5000 + "]" * 5000, "seed: " + "9" * 5000],
                         ids=["nested 5,000 deep", "a 5,000-digit seed"])
def test_config_files_too_deep_or_too_long_are_one_line(tmp_path, text):
    from bathyslam.config import ConfigError, load_config

    path = tmp_path / "c.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError, match="a number too long or nesting too deep"):
        load_config(path)


@needs_real
@pytest.mark.parametrize("name", ["GSF3_08_test_file.gsf", "mbf_em300raw.mb56",
                                  "OS01_sample.kmall"])
def test_a_file_concatenated_with_itself_is_refused(tmp_path, name):
    """Once accepted with every sounding doubled (two pings of one time were taken for two
    heads); a ping that comes twice with the same soundings now names the repeat."""
    from bathyslam.errors import SurveyFormatError
    from bathyslam.io import open_path

    data = (REAL / name).read_bytes()
    path = tmp_path / name
    path.write_bytes(data + data)
    with pytest.raises(SurveyFormatError, match="the file repeated inside itself"):
        open_path(path)


def test_a_csv_with_a_byte_order_mark_and_quotes_reads_as_without(tmp_path, tiny_deep):
    """Spreadsheets save CSV with a BOM and quoted fields; once "missing column t_s"."""
    from bathyslam.io.table import read_table, write_table

    survey = tiny_deep.survey
    plain = write_table(tmp_path / "plain", survey, tiny_deep.truth.poses)
    odd = tmp_path / "odd"
    odd.mkdir()
    for name in ("navigation.csv", "soundings.csv"):
        lines = (plain / name).read_text().splitlines()
        quoted = [",".join(f'"{v}"' for v in line.split(",")) for line in lines]
        (odd / name).write_bytes(b"\xef\xbb\xbf" + "\n".join(quoted).encode() + b"\n")
    a, b = read_table(plain), read_table(odd)
    assert np.array_equal(a.soundings, b.soundings) and np.array_equal(a.ping_time_s, b.ping_time_s)


def test_a_crs_not_meant_for_the_survey_or_a_compound_one_is_refused():
    """EPSG:3031 for data off Belgium and compound EPSG:7415 were taken without a word."""
    from bathyslam.crs import Georef, check_covers
    from bathyslam.errors import BathyslamError

    belgium = (np.array([51.3685]), np.array([3.1393]))
    with pytest.raises(BathyslamError, match=r"EPSG:3031 \(WGS 84 / Antarctic Polar "
                                             r"Stereographic\) is for lat -90..-60"):
        check_covers("EPSG:3031", 51.3685, 3.1393)
    with pytest.raises(BathyslamError,
                       match=r"compound CRS; give its horizontal part \(EPSG:28992\)"):
        Georef.for_fixes(*belgium, "EPSG:7415")
    assert Georef.for_fixes(*belgium, "EPSG:25831").crs == "EPSG:25831"


@needs_real
def test_info_refuses_set_on_a_survey_path():
    out = bathyslam("info", str(REAL / "OS01_sample.kmall"), "--set", "dataset.crs=EPSG:3031")
    assert out.returncode == 2 and "--set applies to a config" in out.stderr


@needs_real
def test_a_run_past_a_file_size_limit_fails_in_one_error_and_lists_nothing_broken(tmp_path):
    """`ulimit -f 410`, a small cell, no PLY: once exit 0 with both GeoTIFFs truncated and in
    the manifest. Every raster is read back: exit 2, an error naming the file, no folder."""
    import resource

    cfg = tmp_path / "small.yaml"
    cfg.write_text(f"dataset:\n  path: {REAL / '0009_150708_R2Testing_0001.xtf'}\n"
                   "mapping:\n  grid_cell_m: 0.02\n  write_ply: false\n")

    def small_files():
        resource.setrlimit(resource.RLIMIT_FSIZE, (410 * 1024, 410 * 1024))

    out = subprocess.run([sys.executable, "-m", "bathyslam", "run", str(cfg), "-o",
                          str(tmp_path / "run"), "--no-viz"], capture_output=True, text=True,
                         cwd=ROOT, preexec_fn=small_files)
    assert out.returncode == 2 and not (tmp_path / "run").exists()
    errors = [line for line in out.stderr.splitlines() if line.startswith("error: ")]
    assert len(errors) == 1 and "map_before.tif: could not be written whole" in errors[0]
    assert "Traceback" not in out.stderr  # (libtiff still prints its own "File too large")


@needs_real
def test_an_xtf_cut_at_a_packet_boundary_keeps_its_last_pings_in_place(tmp_path):
    """Cut right after a ping packet, the last pings lie past the last fix: extrapolated over a
    1 s baseline of fixes, they stay where the whole file puts them (over the last two burst
    fixes, 0.4 ms apart, with each second's fixes in its first 10 ms, the last 11 pings once
    landed up to 35.6 m off)."""
    from bathyslam.io import open_path
    from bathyslam.io.xtf import R2SONIC_BATHY

    raw = (REAL / "0009_150708_R2Testing_0001.xtf").read_bytes()
    offset, ends = 1024, []  # where a file cut just after a ping packet ends
    while offset < len(raw):
        kind = raw[offset + 2]
        offset += int.from_bytes(raw[offset + 10:offset + 14], "little")
        if kind == R2SONIC_BATHY:
            ends.append(offset)
    full = open_path(REAL / "0009_150708_R2Testing_0001.xtf")
    worst = 0.0
    for k in (len(ends) // 2, 2 * len(ends) // 3, 4 * len(ends) // 5):
        path = tmp_path / f"cut{k}.xtf"
        path.write_bytes(raw[:ends[k]])
        cut = open_path(path)
        index = np.searchsorted(full.ping_time_s, cut.ping_time_s)
        assert np.allclose(full.ping_time_s[index], cut.ping_time_s)
        moved = np.linalg.norm(cut.provided_poses[:, :2, 3] - full.provided_poses[index, :2, 3]
                               + np.subtract(cut.meta["origin_m"], full.meta["origin_m"]), axis=1)
        worst = max(worst, float(moved.max()))
    assert worst < 0.2, worst

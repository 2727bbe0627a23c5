"""The main job without the heavy optional libraries: open3d and OpenCV made unimportable.

A folder of stand-in packages that raise ImportError is put first on PYTHONPATH of every
process the command starts (pool workers too), so a single import on the main path fails.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from test_cli import ROOT, bathyslam, tiny_yaml

BLOCKED = {"open3d": "No module named 'open3d' (blocked by the test)",
           "cv2": "No module named 'cv2' (blocked by the test)"}


def blocked_env(tmp_path: Path, messages: dict[str, str] = BLOCKED) -> dict[str, str]:
    """Environment whose Python cannot import the modules in `messages` (each raises it)."""
    stubs = tmp_path / "blocked"
    for module, message in messages.items():
        (stubs / module).mkdir(parents=True, exist_ok=True)
        (stubs / module / "__init__.py").write_text(f"raise ImportError({message!r})\n")
    return {**os.environ, "PYTHONPATH": os.pathsep.join([str(stubs), str(ROOT)])}


def read_ply(path: Path) -> tuple[list[str], np.ndarray]:
    """Property names and vertices of a binary little-endian PLY (a reader independent of ours)."""
    raw = path.read_bytes()
    head, body = raw.split(b"end_header\n", 1)
    lines = head.decode().splitlines()
    assert "format binary_little_endian 1.0" in lines
    types = {"double": "<f8", "uint": "<u4", "int": "<i4", "uchar": "<u1"}
    props = [line.split()[1:] for line in lines if line.startswith("property")]
    dtype = np.dtype([(name, types[t]) for t, name in props])
    n = int(next(line for line in lines if line.startswith("element vertex")).split()[2])
    assert len(body) == n * dtype.itemsize
    return [name for _, name in props], np.frombuffer(body, dtype=dtype)


def test_simulate_and_info_run_without_open3d_and_opencv(tmp_path):
    """`run` itself is tested this way in test_cli (test_run_writes_every_output...)."""
    env = blocked_env(tmp_path)
    check = subprocess.run([sys.executable, "-c", "import open3d"], env=env, capture_output=True,
                           text=True)
    assert check.returncode != 0 and "blocked by the test" in check.stderr
    sim = bathyslam("simulate", str(tiny_yaml(tmp_path)), "-o", str(tmp_path / "sim"), env=env)
    assert sim.returncode == 0, sim.stderr
    info = bathyslam("info", str(tmp_path / "sim"), "--json", env=env)
    assert info.returncode == 0, info.stderr


def test_open3d_back_end_without_its_system_library_is_one_line(monkeypatch):
    """open3d's wheel failing to load libusb gives one line naming the Debian package, raised
    where the open3d GICP back end needs it."""
    import importlib

    import pytest

    from bathyslam import extras
    from bathyslam.config import VerificationConfig
    from bathyslam.errors import BathyslamError
    from bathyslam.registration import fine_register

    real = importlib.import_module

    def broken(name, *args):
        if name == "open3d":
            raise ImportError("libusb-1.0.so.0: cannot open shared object file: No such file or "
                              "directory")
        return real(name, *args)

    monkeypatch.setattr(extras.importlib, "import_module", broken)
    with pytest.raises(BathyslamError) as err:
        fine_register(None, None, np.eye(4), VerificationConfig(method="open3d_gicp"), voxel_m=1.0,
                      max_distance_m=1.0, iterations=1, step_m=1e-3)
    assert str(err.value) == ("verification.method open3d_gicp needs open3d, which cannot load the "
                              "system library libusb-1.0 (Debian/Ubuntu: apt-get install "
                              "libusb-1.0-0)")


def test_benchmark_without_opencv_names_the_extra(tmp_path):
    sys.path.insert(0, str(tmp_path))
    from bathyslam.extras import require
    from bathyslam.errors import BathyslamError
    import pytest

    with pytest.raises(BathyslamError, match=r"needs no_such_module: pip install no_such_module"):
        require("no_such_module", "this test")
    env = blocked_env(tmp_path, {"cv2": "No module named 'cv2'"})
    code = ("from bathyslam.evaluation.baselines import baselines\n"
            "print({b.name: why for b, why in baselines(10.0)})")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert "'SIFT keypoints (Hammond 2015)': \"pip install 'bathyslam[baselines]'\"" in out.stdout
    assert "'Scan Context': None" in out.stdout


def test_a_vendor_reader_without_the_formats_extra_names_it(monkeypatch, tmp_path):
    import importlib

    import pytest

    from bathyslam import extras
    from bathyslam.errors import BathyslamError
    from bathyslam.io import open_path

    real = importlib.import_module

    def missing(name, *args):
        if name in ("GSFU.gsfu", "KMALL.kmall", "pyxtf"):
            raise ImportError(f"No module named {name!r}")
        return real(name, *args)

    monkeypatch.setattr(extras.importlib, "import_module", missing)
    for suffix, what in ((".gsf", "reading GSF"), (".kmall", "reading .kmall"),
                         (".xtf", "reading XTF")):
        path = tmp_path / f"line{suffix}"
        path.write_bytes(b"\0" * 64)
        with pytest.raises(BathyslamError,
                           match=rf"{what} needs .*: pip install 'bathyslam\[formats\]'"):
            open_path(path)

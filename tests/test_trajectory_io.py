"""TUM trajectory files round-trip and reject malformed input."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from bathyslam.errors import BathyslamError
from bathyslam.geometry import make_poses
from bathyslam.trajectory_io import read_tum, write_tum


def test_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    t = 1.5e9 + np.cumsum(rng.uniform(0.5, 1.5, 50))  # POSIX times keep their digits
    poses = make_poses(Rotation.random(50, random_state=1).as_matrix(), rng.normal(0, 100, (50, 3)))
    path = write_tum(tmp_path / "a.tum", t, poses)
    first = path.read_text().splitlines()[0].split()
    assert len(first) == 8 and float(first[0]) == pytest.approx(t[0], abs=1e-6)
    t2, p2 = read_tum(path)
    assert np.allclose(t2, t, atol=1e-6)
    assert np.allclose(p2, poses, atol=1e-6)


def test_bad_files(tmp_path):
    bad = tmp_path / "bad.tum"
    bad.write_text("1 2 3\n")
    with pytest.raises(BathyslamError, match="8 columns"):
        read_tum(bad)
    with pytest.raises(BathyslamError, match="not a readable"):
        read_tum(tmp_path / "none.tum")

"""bathyslam's own survey format: lossless round trip, clear errors on bad files."""

from __future__ import annotations

import numpy as np
import pytest

from bathyslam.errors import SurveyFormatError
from bathyslam.io import open_path
from bathyslam.io.native import read_survey, survey_arrays, write_survey


def test_round_trip_is_lossless(tiny_deep, tmp_path):
    path = write_survey(tiny_deep.survey, tmp_path / "sim")
    back = read_survey(tmp_path / "sim")
    a, b = survey_arrays(tiny_deep.survey), survey_arrays(back)
    assert a.keys() == b.keys()
    for key in a:
        assert a[key].dtype == b[key].dtype and np.array_equal(a[key], b[key], equal_nan=True), key
    assert back.meta["simulation"] == tiny_deep.survey.meta["simulation"]
    assert open_path(path).n_soundings == tiny_deep.survey.n_soundings


def test_loadable_with_numpy_alone(tiny_deep, tmp_path):
    path = write_survey(tiny_deep.survey, tmp_path / "sim")
    with np.load(path) as npz:
        assert '"format": "bathyslam-survey"' in str(npz["meta"])
        assert npz["soundings"].shape == tiny_deep.survey.soundings.shape


def test_bad_files_raise_format_errors(tiny_deep, tmp_path):
    with pytest.raises(SurveyFormatError, match="file not found"):
        read_survey(tmp_path / "missing.npz")
    path = write_survey(tiny_deep.survey, tmp_path / "sim")
    data = path.read_bytes()
    for cut in (0, 100, len(data) // 2, len(data) - 10):
        broken = tmp_path / f"cut{cut}.npz"
        broken.write_bytes(data[:cut])
        with pytest.raises(SurveyFormatError, match=str(broken.name)):
            read_survey(broken)


def test_failed_write_keeps_the_earlier_file(tiny_deep, tmp_path, monkeypatch):
    path = write_survey(tiny_deep.survey, tmp_path / "sim")
    before = path.read_bytes()
    import bathyslam.io.native as native

    def boom(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(native.np.lib.format, "write_array", boom)
    with pytest.raises(OSError):
        write_survey(tiny_deep.survey, tmp_path / "sim")
    assert path.read_bytes() == before
    assert [p.name for p in path.parent.iterdir()] == ["survey.npz"]


def test_survey_names_come_from_the_folder_for_generic_file_names(tmp_path):
    from bathyslam.io import survey_name

    assert survey_name(tmp_path / "north_river" / "survey.npz") == "north_river"
    assert survey_name(tmp_path / "north_river" / "data.cereal") == "north_river"
    assert survey_name(tmp_path / "line_0003.cereal") == "line_0003"

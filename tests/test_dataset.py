"""Opening the survey a config names: the truth comes apart from it, from the file that
carries it or a truth file matched by time, and a damaged truth is one line naming the file."""

import subprocess
import sys
import numpy as np
import pytest

from bathyslam.config import config_from_dict
from bathyslam.dataset import open_survey
from bathyslam.errors import BathyslamError, SurveyFormatError
from bathyslam.io.native import read_survey, read_truth, survey_arrays, write_npz_atomic, \
    write_survey


def _config(path, **dataset):
    return config_from_dict({"dataset": {"format": "bathyslam", "path": str(path), **dataset}})


def test_a_survey_file_carries_its_truth_apart(tiny_deep, tmp_path):
    path = write_survey(tiny_deep.survey, tmp_path / "s", tiny_deep.truth)
    survey, truth = open_survey(_config(path))
    assert survey.n_pings == tiny_deep.survey.n_pings
    np.testing.assert_array_equal(truth.poses, tiny_deep.truth.poses)
    times, again = read_truth(path)
    np.testing.assert_array_equal(times, survey.ping_time_s)
    np.testing.assert_array_equal(again.poses, truth.poses)
    assert open_survey(_config(write_survey(tiny_deep.survey, tmp_path / "plain"))).truth is None


def test_a_truth_file_is_matched_by_ping_time(tiny_deep, tmp_path):
    pings = np.arange(10, 60)
    part = tiny_deep.survey.ping_subset(pings)
    survey_path = write_survey(part, tmp_path / "part")
    truth_path = write_survey(tiny_deep.survey, tmp_path / "truth", tiny_deep.truth)
    _, truth = open_survey(_config(survey_path, truth=str(truth_path)))
    np.testing.assert_array_equal(truth.poses, tiny_deep.truth.poses[pings])
    with pytest.raises(BathyslamError, match="has no true poses"):
        open_survey(_config(survey_path, truth=str(survey_path)))


@pytest.mark.parametrize("damage,fragment", [
    (lambda p: p[:-3], "true_poses has 57 poses for 60 pings"),
    (lambda p: np.where(np.arange(len(p))[:, None, None] == 4, np.nan, p), "NaN"),
    (lambda p: p * np.r_[1.0, 1.0, 2.0, 1.0][None, :, None], "ping 0 has no rotation"),
])
def test_a_damaged_truth_is_one_line_naming_the_file(tiny_deep, tmp_path, damage, fragment):
    part = tiny_deep.survey.ping_subset(np.arange(60))
    arrays = survey_arrays(part)
    arrays["true_poses"] = damage(tiny_deep.truth.poses[:60])
    arrays["meta"] = np.array('{"format": "bathyslam-survey", "version": 1, "name": "x"}')
    path = tmp_path / "bad.npz"
    write_npz_atomic(path, arrays)
    assert read_survey(path).n_pings == 60  # the survey itself reads; its truth does not
    with pytest.raises(SurveyFormatError, match=fragment) as err:
        read_truth(path)
    assert str(path) in str(err.value) and "\n" not in str(err.value)
    cfg = tmp_path / "run.yaml"
    cfg.write_text(f"dataset:\n  format: bathyslam\n  path: {path}\n")
    out = subprocess.run([sys.executable, "-m", "bathyslam", "info", str(cfg)],
                         capture_output=True, text=True)
    assert out.returncode == 2 and len(out.stderr.strip().splitlines()) == 1, out.stderr
    assert fragment.split()[0] in out.stderr


def test_truth_times_must_rise(tiny_deep, tmp_path):
    arrays = survey_arrays(tiny_deep.survey.ping_subset(np.arange(20)))
    arrays["true_poses"] = tiny_deep.truth.poses[:20]
    arrays["ping_time_s"] = arrays["ping_time_s"][::-1].copy()
    arrays["meta"] = np.array('{"format": "bathyslam-survey", "version": 1}')
    write_npz_atomic(tmp_path / "t.npz", arrays)
    with pytest.raises(SurveyFormatError, match="strictly increasing"):
        read_truth(tmp_path / "t.npz")

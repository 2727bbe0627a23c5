"""The run folder object: staging, swap, lock, resume checks, the manifest (in process)."""

from __future__ import annotations

import json

import pytest

from bathyslam.errors import BathyslamError
from bathyslam.run_folder import FolderLock, RunFolder, require_complete


def _complete(folder, text: str) -> None:
    with RunFolder(folder, config_text=text) as rf:
        rf.path("loops.csv").write_text(text)
        rf.commit({"config": text})


def test_a_run_appears_only_when_committed_and_replaces_the_earlier_whole(tmp_path):
    final = tmp_path / "run"
    _complete(final, "first")
    with RunFolder(final, config_text="second") as rf:
        rf.path("loops.csv").write_text("second")
        assert (final / "loops.csv").read_text() == "first"  # the earlier run, untouched
        assert not (final / "other.txt").exists()
        (final / "other.txt").write_text("the user's own file")
        rf.commit({"config": "second"})
    assert (final / "loops.csv").read_text() == "second"
    assert (final / "config.yaml").read_text() == "second"
    assert (final / "other.txt").read_text() == "the user's own file"  # kept, not listed
    manifest = require_complete(final)
    assert set(manifest) == {"config.yaml", "inputs.json", "loops.csv", "report.json"}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]  # no staging, lock or old


def test_a_failed_run_leaves_the_earlier_one_and_a_fresh_run_discards_its_staging(tmp_path):
    final = tmp_path / "run"
    _complete(final, "first")
    with pytest.raises(RuntimeError), RunFolder(final, config_text="second") as rf:
        rf.path("loops.csv").write_text("half")
        raise RuntimeError("killed")
    assert (final / "loops.csv").read_text() == "first"
    assert (tmp_path / ".run.staging" / "loops.csv").exists()  # kept for --resume
    _complete(final, "third")
    assert (final / "loops.csv").read_text() == "third"
    assert not (tmp_path / ".run.staging").exists()


def test_resume_needs_an_unfinished_run_with_the_same_config(tmp_path):
    final = tmp_path / "run"
    with pytest.raises(BathyslamError, match="no unfinished run to resume"):
        RunFolder(final, config_text="a", resume=True).open()
    _complete(final, "a")
    with pytest.raises(BathyslamError, match=r"no unfinished run to resume \(it is complete\)"):
        RunFolder(final, config_text="a", resume=True).open()
    with pytest.raises(RuntimeError), RunFolder(final, config_text="b") as rf:
        rf.path("x").write_text("x")
        (rf.staging / ".x.abc.tmp").write_text("cut short")
        raise RuntimeError
    with pytest.raises(BathyslamError, match="the unfinished run has another config"):
        RunFolder(final, config_text="c", resume=True).open()
    with RunFolder(final, config_text="b", resume=True) as rf:
        assert rf.path("x").read_text() == "x"  # what it had done is still there
        assert not (rf.staging / ".x.abc.tmp").exists()  # a write the kill cut short is gone


def test_a_second_writer_is_refused_in_one_line(tmp_path):
    final = tmp_path / "run"
    with RunFolder(final, config_text="a"):
        with pytest.raises(BathyslamError, match="another bathyslam process is writing") as err:
            RunFolder(final, config_text="a").open()
        assert "\n" not in str(err.value)
        with pytest.raises(BathyslamError, match="another bathyslam process"):
            FolderLock(final).acquire()  # evaluate and export take the same lock
    with FolderLock(final):  # released with the run
        pass


def test_a_kill_inside_the_swap_is_finished_by_the_next_open(tmp_path):
    final = tmp_path / "run"
    _complete(final, "first")
    with RunFolder(final, config_text="second") as rf:
        rf.path("loops.csv").write_text("second")
        # a commit killed after its manifest, between its two renames:
        (rf.staging / "manifest.json").write_text(json.dumps({"complete": True, "files": {}}))
        final.rename(tmp_path / ".run.old")
    assert not final.exists()
    with RunFolder(final, config_text="third", resume=False):
        assert (final / "loops.csv").read_text() == "second"  # the finished run swapped in
        assert not (tmp_path / ".run.old").exists()


def test_it_never_replaces_a_folder_that_is_not_a_run(tmp_path):
    mine = tmp_path / "documents"
    mine.mkdir()
    (mine / "thesis.tex").write_text("years of work")
    with pytest.raises(BathyslamError, match="a folder with other files, not a bathyslam run"):
        RunFolder(mine, config_text="a").open()
    assert (mine / "thesis.tex").read_text() == "years of work"
    with pytest.raises(BathyslamError, match=r"no manifest\.json \(not a finished bathyslam run"):
        require_complete(mine)


def test_a_project_folder_with_a_config_yaml_is_not_taken_for_a_run(tmp_path):
    """`run proj/config.yaml -o proj` once deleted the survey, the notes and raw/ and
    overwrote config.yaml: only a bathyslam manifest makes a folder a run's."""
    proj = tmp_path / "proj"
    (proj / "raw").mkdir(parents=True)
    for name, text in (("config.yaml", "dataset: {}"), ("line.all", "survey"),
                       ("notes.txt", "notes"), ("raw/x.mb56", "raw")):
        (proj / name).write_text(text)
    with pytest.raises(BathyslamError, match="not a bathyslam run"):
        RunFolder(proj, config_text="a").open()
    assert sorted(p.name for p in proj.rglob("*")) == ["config.yaml", "line.all", "notes.txt",
                                                       "raw", "x.mb56"]
    assert (proj / "config.yaml").read_text() == "dataset: {}"


def test_a_rerun_keeps_what_the_user_added_and_refuses_to_replace_it(tmp_path):
    """my_analysis.qgz and figures/ added to a run folder survive a rerun into it; a file of
    the user's that the new run would write stops the swap, naming it."""
    final = tmp_path / "run"
    _complete(final, "first")
    (final / "my_analysis.qgz").write_text("qgis project")
    (final / "figures").mkdir()
    (final / "figures" / "fig1.png").write_text("png")
    _complete(final, "second")
    assert (final / "my_analysis.qgz").read_text() == "qgis project"
    assert (final / "figures" / "fig1.png").read_text() == "png"
    assert "my_analysis.qgz" not in require_complete(final)
    (final / "extra.csv").write_text("mine")
    with pytest.raises(BathyslamError, match="your extra.csv would be replaced"), \
            RunFolder(final, config_text="third") as rf:
        rf.path("extra.csv").write_text("the run's")
        rf.commit({"config": "third"})
    assert (final / "extra.csv").read_text() == "mine"
    assert (final / "loops.csv").read_text() == "second"


def test_output_through_a_symlink_is_the_folder_it_points_to(tmp_path):
    """`-o link` to a folder: the run swaps the real folder; the link stays a link."""
    real = tmp_path / "real"
    real.mkdir()
    link = tmp_path / "link"
    link.symlink_to(real)
    _complete(link, "first")
    _complete(link, "second")
    assert link.is_symlink() and (link / "loops.csv").read_text() == "second"
    assert (real / "loops.csv").read_text() == "second"


def test_resume_refuses_when_the_survey_file_was_replaced(tmp_path):
    """kill -9, replace the survey by another, --resume: it once finished with a mix of the
    two surveys; the input fingerprint (size, time, first and last MiB) now refuses."""
    from bathyslam.config import config_from_dict
    from bathyslam.dataset import input_fingerprint

    survey = tmp_path / "line.all"
    survey.write_bytes(b"a" * 3_000_000)
    cfg = config_from_dict({"dataset": {"path": str(survey)}})
    final = tmp_path / "run"
    with pytest.raises(RuntimeError), RunFolder(final, config_text="a",
                                                inputs=input_fingerprint(cfg)):
        raise RuntimeError("killed")
    with RunFolder(final, config_text="a", resume=True, inputs=input_fingerprint(cfg)):
        pass  # the same file: resumes
    survey.write_bytes(b"a" * 2_999_999 + b"b")  # same size, last byte changed
    with pytest.raises(BathyslamError, match="the input files changed since the unfinished run"):
        RunFolder(final, config_text="a", resume=True, inputs=input_fingerprint(cfg)).open()

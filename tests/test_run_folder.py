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
        (final / "other.txt").write_text("a file of the earlier run")
        rf.commit({"config": "second"})
    assert (final / "loops.csv").read_text() == "second"
    assert (final / "config.yaml").read_text() == "second"
    assert not (final / "other.txt").exists()  # nothing of the earlier run is left
    manifest = require_complete(final)
    assert set(manifest) == {"config.yaml", "loops.csv", "report.json"}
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

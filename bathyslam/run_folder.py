"""The run folder: one run's outputs, written into a staging folder and swapped in whole.

A run writes into `.NAME.staging` beside its folder `NAME`. Only when everything is written
does `commit` add `manifest.json` (every file, its size and SHA-1) and swap the staging folder
in, so a failed or killed run never leaves `NAME` holding a mix of two runs: the earlier run
stays whole until the new one replaces it. `.NAME.lock` (an flock, released by the kernel
when the process dies) keeps a second run out while one is writing. A killed run's staging
folder keeps its config, feature cache and window journal for `run --resume`.
"""

from __future__ import annotations

import errno
import fcntl
import hashlib
import json
import logging
import os
import shutil
from pathlib import Path

from bathyslam.errors import BathyslamError
from bathyslam.outputs import write_json, write_text

log = logging.getLogger(__name__)

MANIFEST = "manifest.json"
CONFIG = "config.yaml"
STATE = "state"  # the resume journal; removed at commit
INPUTS = "inputs.json"  # what identifies the input files, for `--resume`
CACHE = "cache"  # the feature cache; kept, and shared with the next run into the folder
_NOT_LISTED = (CACHE,)


def _sha1(path: Path) -> str:
    h = hashlib.sha1()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


OURS_TOO = (MANIFEST, CACHE, "evaluation.json")  # written by bathyslam, not in the manifest


def _manifest_files(path: Path) -> set[str] | None:
    """The top-level names a bathyslam manifest in `path` lists, or None when there is none
    (a `config.yaml` alone no longer makes a folder ours: any project folder may have one)."""
    try:
        data = json.loads((path / MANIFEST).read_text())
        return {Path(name).parts[0] for name in data["files"]} if data.get("complete") else None
    except (OSError, ValueError, KeyError, TypeError, AttributeError, IndexError):
        return None


def foreign_entries(path: Path) -> list[str]:
    """What a run folder holds that bathyslam did not write (the user's own files): kept
    through a rerun. Everything, for a folder without a bathyslam manifest."""
    ours = _manifest_files(path)
    names = sorted(p.name for p in path.iterdir())
    return names if ours is None else [n for n in names if n not in ours and n not in OURS_TOO]


class FolderLock:
    """An exclusive flock on `.NAME.lock` beside a run folder; refuses in one line when held.
    The kernel drops it when the process dies, so a killed run never leaves it held."""

    def __init__(self, folder: Path) -> None:
        self.folder = Path(folder)
        self.path = self.folder.parent / f".{self.folder.name}.lock"
        self._fd: int | None = None

    def __enter__(self) -> "FolderLock":
        self.acquire()
        return self

    def __exit__(self, *exc) -> None:
        self.release()

    def acquire(self) -> None:
        """Lock; retried if the file was replaced between open and lock (`release` unlinks)."""
        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as err:
                os.close(fd)
                if err.errno in (errno.EWOULDBLOCK, errno.EAGAIN):
                    raise BathyslamError(f"{self.folder}: another bathyslam process is writing "
                                         f"into this folder (it holds {self.path.name}); wait "
                                         f"for it or choose another --output") from None
                raise
            try:
                same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            except FileNotFoundError:
                same = False
            if same:
                self._fd = fd
                return
            os.close(fd)

    def release(self) -> None:
        if self._fd is not None:
            self.path.unlink(missing_ok=True)  # still ours: we hold the lock
            os.close(self._fd)
            self._fd = None


class RunFolder:
    """Owns one run folder: the lock, the staging folder, the manifest and the swap.

    `open` locks and prepares the staging folder (fresh, or the unfinished one with
    `resume`); stages get paths in it from `path`; `commit` writes the manifest and swaps it
    in; `close` releases the lock (a context manager does both ends)."""

    def __init__(self, final: Path, *, config_text: str, resume: bool = False,
                 inputs: dict | None = None) -> None:
        self.final = Path(final).resolve()  # through a symlink once: the swap renames folders
        parent, name = self.final.parent, self.final.name
        self.staging = parent / f".{name}.staging"
        self._old = parent / f".{name}.old"
        self._lock = FolderLock(self.final)
        self.config_text, self.resume = config_text, resume
        self.inputs = inputs or {}  # `dataset.input_fingerprint`: the files the run reads

    def __enter__(self) -> "RunFolder":
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def path(self, name: str) -> Path:
        """Where the run writes `name` (in the staging folder until `commit`)."""
        return self.staging / name

    @property
    def state(self) -> Path:
        """The resume journal's folder."""
        return self.staging / STATE

    @property
    def cache(self) -> Path:
        return self.staging / CACHE

    def open(self) -> None:
        if self.final.exists() and not self.final.is_dir():
            raise BathyslamError(f"{self.final}: exists and is not a folder; choose another "
                                 f"--output")
        self.final.parent.mkdir(parents=True, exist_ok=True)
        self._lock.acquire()
        try:
            self._finish_interrupted_swap()
            if self.final.is_dir() and any(self.final.iterdir()) \
                    and _manifest_files(self.final) is None:
                raise BathyslamError(f"{self.final}: a folder with other files, not a bathyslam "
                                     f"run (no manifest.json of one); choose another --output")
            if self.resume:
                self._check_resumable()
            else:
                self._start_fresh()
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        self._lock.release()

    def _finish_interrupted_swap(self) -> None:
        """A run killed inside `commit`, after its manifest was written, is complete in
        staging: finish its swap. The files the user added to the run folder move into the
        new one first (a name the new run also wrote stops the swap, naming it)."""
        if (self.staging / MANIFEST).is_file():
            keep = foreign_entries(self.final) if self.final.is_dir() else []
            clash = [n for n in keep if (self.staging / n).exists()]
            if clash:
                raise BathyslamError(f"{self.final}: your {', '.join(clash)} would be replaced "
                                     f"by this run's; move them away and run again (the new "
                                     f"run is in {self.staging})")
            for name in keep:
                os.replace(self.final / name, self.staging / name)
            if self._old.exists() and self.final.exists():
                shutil.rmtree(self._old)
            if self.final.exists():
                os.replace(self.final, self._old)
            os.replace(self.staging, self.final)
        if self._old.exists():
            shutil.rmtree(self._old)

    def _check_resumable(self) -> None:
        if not self.staging.is_dir() or not (self.staging / CONFIG).is_file():
            done = " (it is complete)" if (self.final / MANIFEST).is_file() else ""
            raise BathyslamError(f"{self.final}: no unfinished run to resume{done}; run "
                                 f"without --resume")
        if (self.staging / CONFIG).read_text() != self.config_text:
            raise BathyslamError(f"{self.final}: the unfinished run has another config "
                                 f"({self.staging / CONFIG}); resume with the same config and "
                                 f"--set values, or run without --resume")
        try:
            started = json.loads((self.staging / INPUTS).read_text())
        except (OSError, ValueError):
            started = None
        if started != self.inputs:
            changed = sorted(set(started or {}) ^ set(self.inputs) | {
                k for k in self.inputs if (started or {}).get(k) != self.inputs[k]})
            raise BathyslamError(f"{self.final}: the input files changed since the unfinished "
                                 f"run started ({', '.join(changed[:2]) or INPUTS}); run without "
                                 "--resume")
        for tmp in self.staging.rglob(".*.tmp*"):  # a write the kill cut short
            tmp.unlink()
        log.info("resuming the unfinished run in %s", self.staging)

    def _start_fresh(self) -> None:
        if self.staging.exists():
            log.warning("%s: discarding an unfinished run there (continue one with --resume)",
                        self.final)
            shutil.rmtree(self.staging)
        self.staging.mkdir()
        if (self.final / CACHE).is_dir():  # the feature cache lives on: hard links, no copy
            shutil.copytree(self.final / CACHE, self.cache, copy_function=os.link)
        write_text(self.staging / CONFIG, self.config_text)
        write_json(self.staging / INPUTS, self.inputs)

    def commit(self, report: dict) -> None:
        """report.json and manifest.json, then the staging folder replaces the run folder."""
        shutil.rmtree(self.state, ignore_errors=True)
        write_json(self.staging / "report.json", report)
        files = sorted(p for p in self.staging.rglob("*") if p.is_file()
                       and p.relative_to(self.staging).parts[0] not in _NOT_LISTED)
        write_json(self.staging / MANIFEST, {"complete": True, "files": {
            str(p.relative_to(self.staging)): {"bytes": p.stat().st_size, "sha1": _sha1(p)}
            for p in files}})
        self._finish_interrupted_swap()


def require_complete(run_dir: Path, *, verify: bool = False) -> dict:
    """The manifest of a complete run folder, or one line saying why the folder is not one;
    with `verify`, also why a file differs from the manifest (size or SHA-1)."""
    run_dir = Path(run_dir)
    manifest = run_dir / MANIFEST
    if not manifest.is_file():
        unfinished = (run_dir.parent / f".{run_dir.name}.staging").is_dir()
        why = ("its run did not finish: resume it with `run CONFIG -o "
               f"{run_dir} --resume`" if unfinished else
               "not a finished bathyslam run folder")
        raise BathyslamError(f"{run_dir}: no {MANIFEST} ({why})")
    try:
        entries = json.loads(manifest.read_text())["files"]
    except (ValueError, KeyError, TypeError, UnicodeDecodeError):
        raise BathyslamError(f"{manifest}: not a bathyslam manifest") from None
    missing = [name for name in entries if not (run_dir / name).is_file()]
    if missing:
        raise BathyslamError(f"{run_dir}: incomplete, {len(missing)} file(s) of its manifest "
                             f"missing ({', '.join(missing[:3])})")
    for name, entry in entries.items() if verify else ():
        p = run_dir / name
        if p.stat().st_size != entry.get("bytes") or _sha1(p) != entry.get("sha1"):
            raise BathyslamError(f"{p}: changed since the run wrote it (not the size or SHA-1 "
                                 "its manifest.json lists)")
    return entries


def record_files(run_dir: Path, names: list[str]) -> None:
    """Update the manifest of a complete run for files rewritten in it (`export`)."""
    manifest = run_dir / MANIFEST
    data = json.loads(manifest.read_text())
    for name in names:
        p = run_dir / name
        data["files"][name] = {"bytes": p.stat().st_size, "sha1": _sha1(p)}
    write_json(manifest, data)


class PlainFolder:
    """A folder written in place, for the benchmark's sub-runs and for tests: no staging,
    lock or journal, same interface as `RunFolder`."""

    state = None

    def __init__(self, root: Path, *, config_text: str) -> None:
        self.final = Path(root)
        self.final.mkdir(parents=True, exist_ok=True)
        write_text(self.final / CONFIG, config_text)

    def path(self, name: str) -> Path:
        return self.final / name

    @property
    def cache(self) -> Path:
        return self.final / CACHE

    def commit(self, report: dict) -> None:
        write_json(self.final / "report.json", report)

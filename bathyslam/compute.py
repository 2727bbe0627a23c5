"""One executor interface for per-keyframe work: serial, local processes, or a Dask cluster.

`executor(cfg)` yields an object with `map(fn, items, progress=None) -> list` that returns
results in input order, so every backend gives exactly the serial results;
`hold(value)`: an object the workers keep for the run (a survey's keyframes, its feature
maps), which a local pool's workers inherit when they fork, so that items refer to it; and
`shared(key, make)`: data many tasks read (a keyframe's feature maps, its crop), which a
cluster receives once and keeps, and local workers make themselves from what they hold, so
that tasks carry a reference instead of the arrays.
`dask` connects to an existing dask.distributed scheduler (`compute.scheduler`); no
home-made job queue.
"""

from __future__ import annotations

import multiprocessing
import os
import sys
import uuid
from collections import OrderedDict
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, fields, is_dataclass, replace
from functools import cache, partial
from typing import Any, Callable, Hashable, Iterable, Iterator, Protocol, Sequence

import numpy as np
from threadpoolctl import ThreadpoolController

from bathyslam.config import ComputeConfig
from bathyslam.errors import BathyslamError

Progress = Callable[[int, int], None]


class Executor(Protocol):
    """What every backend offers: `fn` over `items`, results in input order, on `workers`
    processes (or threads) at once."""

    workers: int

    def map(self, fn: Callable, items: Sequence, progress: Progress | None = None) -> list: ...

    def hold(self, value: Any) -> Any:
        """What to put in an item for `value`, which the workers keep for the run (it must
        not change after): a reference the workers of a forked local pool resolve from
        their own memory, else the value itself. The same object gives the same reference."""
        ...

    def shared(self, key: Hashable, make: Callable[[], Any]) -> Any:
        """What to put in an item for `make()`'s value, which many tasks read: the value
        itself where tasks run beside it, a reference the cluster resolves on a cluster
        (made and sent once per key), or, in a forked local pool, `make` itself, called in
        the worker (build it from `hold`'s references, so that it pickles small)."""
        ...


def _collect(results: Iterable, total: int, progress: Progress | None) -> list:
    """Gather results in order, reporting (done, total) after each."""
    out = []
    for result in results:
        out.append(result)
        if progress:
            progress(len(out), total)
    return out


class Recent:
    """The values made for the last `size` keys asked for (the least recent dropped first)."""

    def __init__(self, size: int) -> None:
        if size < 1:
            raise ValueError(f"Recent needs room for one value at least, got {size}")
        self.size, self._values = size, OrderedDict()

    def get(self, key: Hashable, make: Callable[[], object]):
        if key in self._values:
            self._values.move_to_end(key)
        else:
            self._values[key] = make()
            if len(self._values) > self.size:
                self._values.popitem(last=False)
        return self._values[key]


@cache
def _blas() -> ThreadpoolController:
    """The process's thread pools, found once (finding them costs 0.5 ms a call)."""
    return ThreadpoolController()


def _one_thread(fn: Callable, item: Any) -> Any:
    """fn(item) with BLAS on one thread, in every executor: the workers already fill the
    cores (two BLAS threads per worker made feature maps 25 % slower on 2 cores), and BLAS
    results can differ in the last bit with the thread count, so serial must match."""
    with _blas().limit(limits=1):
        return fn(item)


class SerialExecutor:
    """Runs everything in this process."""

    workers = 1

    def map(self, fn: Callable, items: Sequence, progress: Progress | None = None) -> list:
        return _collect(map(partial(_one_thread, fn), items), len(items), progress)

    def hold(self, value: Any) -> Any:
        return value

    def shared(self, key: Hashable, make: Callable[[], Any]) -> Any:
        return make()


# what this process holds for its pool's workers, by key: a worker forked after an entry was
# made has its own copy of the entry (and of the object), and resolves `Held(key)` to it
_HELD: dict[str, Any] = {}


class Held:
    """A reference to an object held in `_HELD`: pickled as its key, so that an item refers
    to a survey-sized object without carrying it."""

    def __init__(self, key: str) -> None:
        self.key = key

    def __reduce__(self):
        return _inherited, (self.key,)


def _inherited(key: str) -> Any:
    """The object `Held(key)` refers to, in a worker forked after it was held."""
    if key not in _HELD:
        raise RuntimeError(f"held object {key} is not in this process (forked before it "
                           "was held, or not forked)")
    return _HELD[key]


@dataclass(frozen=True)
class _Made:
    """`make()`'s value, made where the item is run (a forked worker)."""

    make: Callable[[], Any]


def _resolved(value: Any) -> Any:
    """`value` with each `_Made` in it (through tuples, lists, dicts and dataclass fields)
    replaced by what it makes."""
    if isinstance(value, _Made):
        return value.make()
    if isinstance(value, (tuple, list)):
        return type(value)(_resolved(v) for v in value)
    if isinstance(value, dict):
        return {k: _resolved(v) for k, v in value.items()}
    if is_dataclass(value) and not isinstance(value, type):
        return replace(value, **{f.name: _resolved(getattr(value, f.name))
                                 for f in fields(value) if f.init})
    return value


def _run_resolved(fn: Callable, item: Any) -> Any:
    """A forked worker's task: the item's `_Made` values made, then fn on one BLAS thread."""
    return _one_thread(fn, _resolved(item))


class ProcessExecutor:
    """A local process pool (one process per core by default). Forked (on Linux), its
    workers inherit what this process holds: items refer to it, and `shared` data is made
    in the worker from it. A pool forked before the latest `hold` is replaced by a fresh
    fork at the next `map` (a run holds its feature maps once they are made: one re-fork)."""

    def __init__(self, workers: int, initializer: Callable | None = None,
                 initargs: tuple = ()) -> None:
        from concurrent.futures import ProcessPoolExecutor

        self.workers, self._make = workers, ProcessPoolExecutor
        self._start = dict(initializer=initializer, initargs=initargs)
        # fork is safe on Linux, and asked for (Python 3.14 defaults to forkserver there);
        # elsewhere workers start fresh, and items carry values
        self._forks = sys.platform.startswith("linux")
        self._keys: dict[int, str] = {}  # id of each held object -> its key in _HELD
        self._pool, self._pool_holds = None, 0  # the pool and how many keys it was forked with

    def hold(self, value: Any) -> Any:
        if not self._forks:
            return value
        if id(value) not in self._keys:
            self._keys[id(value)] = key = uuid.uuid4().hex
            _HELD[key] = value
        return Held(self._keys[id(value)])

    def shared(self, key: Hashable, make: Callable[[], Any]) -> Any:
        return _Made(make) if self._forks else make()

    def _current(self):
        """The pool, forked after every hold so far."""
        if self._pool is None or self._pool_holds < len(self._keys):
            if self._pool is not None:
                self._pool.shutdown()
            context = multiprocessing.get_context("fork") if self._forks else None
            self._pool = self._make(max_workers=self.workers, mp_context=context, **self._start)
            self._pool_holds = len(self._keys)
        return self._pool

    def map(self, fn: Callable, items: Sequence, progress: Progress | None = None) -> list:
        # chunks of at most 1/64 of a worker's share: the last chunk one worker takes, while the
        # other has none left, is the map's tail (the 100 % survey's feature maps came in
        # chunks of 97 keyframes, 9 s of work; now 24)
        chunk = max(1, len(items) // (64 * self.workers))
        return _collect(self._current().map(partial(_run_resolved, fn), items, chunksize=chunk),
                        len(items), progress)

    def close(self, *, now: bool = False) -> None:
        """Shut the pool down (`now`: its workers stopped at once, queued tasks dropped) and
        let go of what it held."""
        if self._pool is not None:
            if now:
                for process in list((getattr(self._pool, "_processes", None) or {}).values()):
                    process.terminate()
            self._pool.shutdown(wait=True, cancel_futures=now)
            self._pool = None
        for key in self._keys.values():
            _HELD.pop(key, None)
        self._keys.clear()


class DaskExecutor:
    """Tasks on a dask.distributed cluster, gathered back in input order. Shared data is
    scattered once per key and stays on the cluster while the executor lives; a dataclass
    item travels as its fields, so that the references in them reach the task as values;
    an array item (a keyframe's points) is scattered, so the task graph holds references."""

    def __init__(self, client) -> None:
        self.client = client
        self._shared: dict[Hashable, Any] = {}

    @property
    def workers(self) -> int:
        """Threads over the cluster's workers now (it may grow or shrink)."""
        return max(1, sum(self.client.nthreads().values()))

    def hold(self, value: Any) -> Any:
        return value

    def shared(self, key: Hashable, make: Callable[[], Any]) -> Any:
        if key not in self._shared:
            self._shared[key] = self.client.scatter(make(), hash=False)
        return self._shared[key]

    def map(self, fn: Callable, items: Sequence, progress: Progress | None = None) -> list:
        from distributed import as_completed

        calls = [(type(item), {f.name: getattr(item, f.name) for f in fields(item)})
                 if is_dataclass(item) and not isinstance(item, type) else (None, item)
                 for item in items]
        arrays = [n for n, (kind, value) in enumerate(calls) if isinstance(value, np.ndarray)]
        if arrays:
            scattered = self.client.scatter([calls[n][1] for n in arrays], hash=False)
            for n, ref in zip(arrays, scattered):
                calls[n] = (None, ref)
        futures = self.client.map(partial(_remote, fn), calls, pure=False)
        for done, _ in enumerate(as_completed(futures), start=1):
            if progress:
                progress(done, len(futures))
        return self.client.gather(futures)


def _remote(fn: Callable, call: tuple) -> Any:
    """A dask task: the item rebuilt from its fields (references resolved by now), then fn."""
    kind, value = call
    return _one_thread(fn, value if kind is None else kind(**value))


@cache
def _glibc():
    """The C library when it is glibc (Linux), else None: the allocator calls below are
    glibc's."""
    import ctypes

    if not sys.platform.startswith("linux"):
        return None
    try:
        return ctypes.CDLL("libc.so.6")
    except OSError:
        return None


def keep_freed_memory() -> None:
    """Have glibc keep freed memory for reuse rather than hand it back to the OS at once.
    By default a process returns large freed blocks (numpy's temporaries: a keyframe's
    (8192, 100) neighbour arrays) and page-faults them in again on the next call: 25 % of the
    feature maps' time in a fresh process (136 against 103 ms a keyframe), and the place
    score took 2 or 4 ms a pair by the allocator's history. Blocks under 32 MB come from the
    heap, and up to 128 MB of free heap is kept; the CLI and its workers call this. No-op
    off glibc."""
    libc = _glibc()
    if libc is not None:
        m_trim_threshold, m_mmap_threshold = -1, -3
        libc.mallopt(m_mmap_threshold, 32 << 20)
        libc.mallopt(m_trim_threshold, 128 << 20)


def return_freed_memory() -> None:
    """Hand the heap's free pages back to the OS now (glibc's malloc_trim). What
    `keep_freed_memory` keeps stays resident until then, and arrays over 32 MB come from
    mmap, not from it: the 100 % survey's feature maps (3,123 arrays of 0.4 MB, 1.2 GB)
    freed before the mapping stage still counted in the run's peak. No-op off glibc."""
    libc = _glibc()
    if libc is not None:
        libc.malloc_trim(0)


def _die_with_parent(parent: int) -> None:
    """Pool worker start: leave SIGINT to the parent (Ctrl-C reaches the whole process
    group; the parent reports it once), let SIGTERM end the worker quietly and, on Linux, ask
    the kernel for SIGKILL when the parent dies (kill -9 of a run left its workers computing
    for minutes)."""
    import ctypes
    import signal

    keep_freed_memory()
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)  # the CLI's handler is the parent's alone
    if sys.platform.startswith("linux"):
        pr_set_pdeathsig = 1
        ctypes.CDLL(None, use_errno=True).prctl(pr_set_pdeathsig, signal.SIGKILL)
        if os.getppid() != parent:  # the parent died before the call
            os._exit(1)


@contextmanager
def executor(cfg: ComputeConfig) -> Iterator[Executor]:
    """The configured executor, shut down (or disconnected) on exit."""
    if cfg.executor == "serial" or (cfg.executor == "processes" and local_workers(cfg) <= 1):
        yield SerialExecutor()
    elif cfg.executor == "processes":
        pool = ProcessExecutor(local_workers(cfg), initializer=_die_with_parent,
                               initargs=(os.getpid(),))
        try:
            yield pool
        except BaseException:  # interrupted or failed: stop the workers now, not after their tasks
            pool.close(now=True)
            raise
        pool.close()
    else:
        try:
            from distributed import Client
        except ImportError:
            raise BathyslamError("compute.executor=dask needs dask.distributed: "
                                 "pip install 'bathyslam[dask]'") from None
        if not cfg.scheduler:
            raise BathyslamError("compute.executor=dask needs compute.scheduler "
                                 "(the address of a running dask scheduler)")
        try:
            client = Client(cfg.scheduler, timeout=cfg.connect_timeout_s)
        except OSError as err:
            raise BathyslamError(f"cannot reach the dask scheduler at {cfg.scheduler} "
                                 f"({err})") from None
        try:
            yield DaskExecutor(client)
        finally:
            client.close()


def thread_map(fn: Callable, items: Iterable, threads: int) -> list:
    """`[fn(item) for item in items]` on `threads` threads of this process, for numpy work that
    releases the GIL; interrupted or failed, the items not started yet are dropped, not run."""
    pool = ThreadPoolExecutor(max(threads, 1))
    try:
        return list(pool.map(fn, items))
    finally:
        pool.shutdown(cancel_futures=True)


def local_workers(cfg: ComputeConfig) -> int:
    """How many cores of this machine the run may keep busy: the local pool's processes, or
    the threads of work the core's process does itself (1 with the serial executor)."""
    if cfg.executor == "serial":
        return 1
    return cfg.workers or os.cpu_count() or 1

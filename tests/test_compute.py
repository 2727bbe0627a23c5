"""Executors: serial, processes and a Dask LocalCluster give identical feature maps."""

from __future__ import annotations

import operator
import pickle
import sys
import warnings
from functools import partial

import numpy as np
import pytest

from bathyslam.compute import _HELD, executor
from bathyslam.config import ComputeConfig, PcssConfig
from bathyslam.errors import BathyslamError
from bathyslam.pcss.detector import FeatureCache


def _clouds(n: int = 6) -> list[np.ndarray]:
    rng = np.random.default_rng(0)
    out = []
    for _ in range(n):
        xy = rng.uniform(-20, 20, (600, 2))
        out.append(np.column_stack([xy, np.sin(xy[:, 0] / 3) + rng.normal(0, 0.05, 600)]))
    return out


def _maps(cfg: ComputeConfig, clouds) -> list[np.ndarray]:
    seen = []
    with executor(cfg) as pool:
        result = pool.map(FeatureCache(PcssConfig(neighbours=16)), clouds,
                          progress=lambda k, n: seen.append((k, n)))
    assert seen[-1] == (len(clouds), len(clouds))
    return [fm.maps for fm in result]


def test_processes_equal_serial():
    clouds = _clouds()
    serial = _maps(ComputeConfig(executor="serial"), clouds)
    procs = _maps(ComputeConfig(executor="processes", workers=2), clouds)
    assert all(np.array_equal(a, b) for a, b in zip(serial, procs))


def _row_sums(pool, rows: np.ndarray) -> list[float]:
    """Sums of `rows`' rows, each task reading its row through `hold` and `shared`."""
    held = pool.hold(rows)
    items = [(pool.shared(("rows", k), partial(operator.getitem, held, k)), k)
             for k in range(len(rows))]
    return pool.map(_first_sum, items)


def _first_sum(item) -> float:
    return float(np.sum(item[0]))


def test_a_local_pool_reads_held_data_in_the_workers_and_items_carry_only_references():
    rows = np.arange(40 * 200_000, dtype=np.float64).reshape(40, -1)  # 64 MB
    with executor(ComputeConfig(executor="serial")) as pool:
        serial = _row_sums(pool, rows)
    with executor(ComputeConfig(executor="processes", workers=2)) as pool:
        warm = pool.map(float, [1, 2])  # workers forked before the hold: replaced
        held = pool.hold(rows)
        item = (pool.shared(("rows", 3), partial(operator.getitem, held, 3)), 3)
        assert len(pickle.dumps(item)) < 1_000  # a 1.6 MB row by reference
        assert pool.hold(rows).key == held.key  # the same object, held once
        assert _row_sums(pool, rows) == serial
        assert _HELD
    assert warm == [1.0, 2.0]
    assert not _HELD  # let go when the executor closes


def test_dask_local_cluster_equals_serial():
    distributed = pytest.importorskip("distributed")
    clouds = _clouds()
    serial = _maps(ComputeConfig(executor="serial"), clouds)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None, host="127.0.0.1") as cluster:
        remote = _maps(ComputeConfig(executor="dask", scheduler=cluster.scheduler_address), clouds)
    assert all(np.array_equal(a, b) for a, b in zip(serial, remote))


def test_dask_scatters_array_items_instead_of_putting_them_in_the_graph():
    distributed = pytest.importorskip("distributed")
    arrays = [np.full((500_000, 3), float(k)) for k in range(4)]  # 48 MB in all
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None, host="127.0.0.1") as cluster:
        with executor(ComputeConfig(executor="dask", scheduler=cluster.scheduler_address)) as pool:
            with warnings.catch_warnings():
                warnings.filterwarnings("error", "Sending large graph")
                sums = pool.map(np.sum, arrays)
    assert sums == [1_500_000.0 * k for k in range(4)]


def test_dask_needs_a_reachable_scheduler():
    with pytest.raises(BathyslamError, match="needs compute.scheduler"):
        with executor(ComputeConfig(executor="dask")):
            pass
    with pytest.raises(BathyslamError, match="cannot reach the dask scheduler"):
        with executor(ComputeConfig(executor="dask", scheduler="tcp://127.0.0.1:1",
                                    connect_timeout_s=1)):
            pass


def test_feature_cache_recomputes_damaged_entries(tmp_path):
    cloud = _clouds(1)[0]
    cache = FeatureCache(PcssConfig(neighbours=16), tmp_path)
    good = cache(cloud).maps
    (entry,) = tmp_path.glob("*.npz")
    for damage in (b"", b"PK\x03\x04garbage", entry.read_bytes()[:-100]):
        entry.write_bytes(damage)
        assert np.array_equal(cache(cloud).maps, good)
    bad = good.copy()
    bad[3, 2] = np.nan  # a whole file whose maps are not the ones its checksum names
    np.savez(entry, maps=bad, digest=np.load(entry)["digest"])
    assert np.array_equal(cache(cloud).maps, good)
    assert [p.name for p in tmp_path.iterdir()] == [entry.name]  # no temporary left


def test_two_processes_writing_one_cache_entry_never_collide(tmp_path):
    import subprocess

    np.save(tmp_path / "cloud.npy", _clouds(1)[0])
    code = ("import numpy as np, sys; from pathlib import Path\n"
            "from bathyslam.config import PcssConfig; from bathyslam.pcss.detector import "
            "FeatureCache\n"
            "c = np.load(sys.argv[1]); d = Path(sys.argv[2])\n"
            "for k in range(15):\n"
            "    FeatureCache(PcssConfig(neighbours=16), d / str(k))(c)\n")
    procs = [subprocess.Popen([sys.executable, "-c", code, str(tmp_path / "cloud.npy"),
                               str(tmp_path / "cache")], stderr=subprocess.PIPE, text=True)
             for _ in range(2)]
    errors = [p.communicate()[1] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], errors
    assert all(len(list((tmp_path / "cache" / str(k)).iterdir())) == 1 for k in range(15))


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's allocator")
def test_freed_memory_stays_resident_until_returned():
    """The run frees its feature maps (many 0.4 MB arrays) before the mapping stage; with
    the CLI's allocator settings they stay resident until `return_freed_memory`."""
    import subprocess

    code = ("import numpy as np\n"
            "from bathyslam.compute import keep_freed_memory, return_freed_memory\n"
            "def rss():\n"
            "    return next(int(l.split()[1]) for l in open('/proc/self/status')\n"
            "                if l.startswith('VmRSS')) / 1024\n"
            "keep_freed_memory()\n"
            "maps, records = [], []\n"
            "for k in range(500):  # 200 MB, with small survivors between the arrays\n"
            "    maps.append(np.ones((8192, 6))); records.append(np.ones(300))\n"
            "held = rss(); maps = None; freed = rss(); return_freed_memory()\n"
            "print(held, freed, rss())\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    held, freed, returned = map(float, out.stdout.split())
    assert freed > held - 20  # freed, but still resident
    assert returned < freed - 150  # MB handed back

"""Executors: serial, processes and a Dask LocalCluster give identical feature maps."""

from __future__ import annotations

import numpy as np
import pytest

from bathyslam.compute import executor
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


def test_dask_local_cluster_equals_serial():
    distributed = pytest.importorskip("distributed")
    clouds = _clouds()
    serial = _maps(ComputeConfig(executor="serial"), clouds)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None, host="127.0.0.1") as cluster:
        remote = _maps(ComputeConfig(executor="dask", scheduler=cluster.scheduler_address), clouds)
    assert all(np.array_equal(a, b) for a, b in zip(serial, remote))


def test_dask_needs_a_reachable_scheduler():
    with pytest.raises(BathyslamError, match="needs compute.scheduler"):
        with executor(ComputeConfig(executor="dask")):
            pass
    with pytest.raises(BathyslamError, match="cannot reach the dask scheduler"):
        with executor(ComputeConfig(executor="dask", scheduler="tcp://127.0.0.1:1",
                                    connect_timeout_s=1)):
            pass

"""Test configuration: every test that touches Warp runs on every available device."""

import pytest
import warp as wp

wp.config.log_level = wp.LOG_WARNING
wp.init()

DEVICES = ["cpu"] + (["cuda:0"] if wp.is_cuda_available() else [])


@pytest.fixture(params=DEVICES)
def device(request) -> str:
    """A Warp device alias: "cpu" always, "cuda:0" when a CUDA GPU is present."""
    return request.param


@pytest.fixture(scope="session")
def dask_cluster():
    """A local Dask cluster of two single-threaded worker processes (as the sweep's embedded cluster
    makes them, one per core) and a client of it, shared by the sweep tests."""
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None, memory_limit=0) as cluster:
        with distributed.Client(cluster) as client:
            yield cluster, client

"""Shared fixtures. Real-data tests use ``data_dir`` and skip visibly when it is absent."""

import os

# small matrix maths (tracker, CasADi) is slower with competing BLAS threads on 2 cores;
# set before numpy is imported (the malloc settings only reach subprocesses: .ci/run exports them)
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MALLOC_MMAP_THRESHOLD_", "1000000000")

import numpy as np  # noqa: E402
import pytest  # noqa: E402


@pytest.fixture(scope="session")
def data_dir():
    from diffusearch.data.paths import default_data_dir

    d = default_data_dir()
    if d is None or not d.is_dir():
        pytest.skip("real-data test: ../shared/data/commonroad not found (set DIFFUSEARCH_DATA)")
    return d


@pytest.fixture
def rng():
    return np.random.default_rng(0)


@pytest.fixture
def batch1_torch(monkeypatch):
    """Eager reward (a compile would dominate a short test) on 1 torch thread (2 stall on this
    2-core CPU); the caller's thread count is restored afterwards."""
    import torch

    monkeypatch.setenv("DIFFUSEARCH_COMPILE", "0")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)

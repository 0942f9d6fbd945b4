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

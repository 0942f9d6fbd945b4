"""Shared fixtures. Real-data tests use ``data_dir`` and skip visibly when it is absent."""

import os

# small matrix maths (tracker, CasADi) is slower with competing BLAS threads on 2 cores;
# set before numpy is imported (the malloc settings only reach subprocesses: .ci/run exports them)
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MALLOC_MMAP_THRESHOLD_", "1000000000")

import atexit  # noqa: E402
import sys  # noqa: E402

import numpy as np  # noqa: E402
import pytest  # noqa: E402

# --------------------------------------------------------------------- nanobind leak reports
# The drivability checker's and the CLCS's nanobind bindings (commonroad_dc.pycrcc,
# commonroad_clcs.pycrccosy) print "nanobind: leaked ..." reports to stderr when the interpreter
# exits (the reactive planner keeps collision objects in module state), ~100 lines after pytest's
# summary. Neither module exposes nanobind's set_leak_warnings, so at exit stderr is passed
# through a filter that drops exactly those lines (the same pattern .ci/run filters); any other
# output at exit still shows. DIFFUSEARCH_SHOW_NANOBIND_LEAKS=1 keeps them.
_NANOBIND_MODULES = ("commonroad_dc.pycrcc", "commonroad_clcs.pycrccosy")
_LEAK_FILTER = r"""
import re, sys
drop = re.compile(rb"^nanobind: |^ - (leaked |\.\.\. skipped)")
out = sys.stdout.buffer
for line in sys.stdin.buffer:
    if not drop.match(line):
        out.write(line)
        out.flush()
"""


def _filter_nanobind_leak_reports() -> None:
    """Route fd 2 through a child process that drops nanobind's leak lines (at exit only; the
    child ends when this process has exited and the pipe closes)."""
    try:
        sys.stderr.flush()
        r, w = os.pipe()  # both ends close-on-exec: the child holds only its dup2 copies
        err = os.dup(2)
        os.posix_spawn(sys.executable, [sys.executable, "-I", "-S", "-c", _LEAK_FILTER],
                       os.environ, file_actions=[(os.POSIX_SPAWN_DUP2, r, 0),
                                                 (os.POSIX_SPAWN_DUP2, err, 1)])
        os.dup2(w, 2)
        for fd in (r, w, err):
            os.close(fd)
    except (OSError, AttributeError):  # no filter: the reports show, nothing else changes
        pass


def pytest_unconfigure(config):
    if os.environ.get("DIFFUSEARCH_SHOW_NANOBIND_LEAKS") == "1" or os.name != "posix":
        return
    if any(m in sys.modules for m in _NANOBIND_MODULES):
        atexit.register(_filter_nanobind_leak_reports)


# --------------------------------------------------------------------- slow tests
# ``@pytest.mark.slow`` tests are deselected by default, so that a developer's
# ``python -m pytest -q`` stays quick; ``--runslow`` or DIFFUSEARCH_RUN_SLOW=1 selects them
# (.ci/run exports it, so CI runs them with the README's test command). A ``-m`` expression
# that names ``slow`` decides on its own (``-m slow`` runs only them).
def pytest_addoption(parser):
    parser.addoption("--runslow", action="store_true", default=False,
                     help="also run tests marked slow (or set DIFFUSEARCH_RUN_SLOW=1)")


def _run_slow(config) -> bool:
    return (config.getoption("--runslow") or os.environ.get("DIFFUSEARCH_RUN_SLOW") == "1"
            or "slow" in (config.getoption("markexpr") or ""))


def pytest_collection_modifyitems(config, items):
    if _run_slow(config):
        return
    slow = [it for it in items if it.get_closest_marker("slow") is not None]
    if slow:
        config.hook.pytest_deselected(items=slow)
        items[:] = [it for it in items if it.get_closest_marker("slow") is None]


def pytest_report_header(config):
    if not _run_slow(config):
        return "slow tests deselected (--runslow or DIFFUSEARCH_RUN_SLOW=1 runs them)"
    return None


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

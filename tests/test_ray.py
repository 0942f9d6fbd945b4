"""The Ray path for real: a local 2-CPU cluster runs short simulations whose rows equal the
local process pool's (and the in-process run's)."""

import pytest
from worlds import busy_scene, road_scene

from diffusearch.experiments.benchmark import Job, RunConfig, run_jobs
from diffusearch.experiments.store import ResultStore

ray = pytest.importorskip("ray")

CFG = RunConfig(duration_s=2.0, min_duration_s=2.0)
_VOLATILE = ("runtime_s", "planner_ms_mean", "planner_ms_max", "planner_ms_median")


def _strip(rows):
    return {r["key"]: {k: v for k, v in r.items() if k not in _VOLATILE} for r in rows}


@pytest.mark.slow
def test_ray_local_cluster_equals_process_pool(tmp_path):
    scenes = [busy_scene("busy_a"), road_scene([], name="empty_b")]
    jobs = [Job(p, "idm", i, s.name) for i, s in enumerate(scenes) for p in ("idm", "expert")]
    pool = ResultStore(tmp_path / "pool.jsonl")
    st_pool = run_jobs(jobs, scenes, pool, CFG, workers=2, progress=False)
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
             runtime_env={"env_vars": {"OMP_NUM_THREADS": "1"}})
    try:
        assert ray.cluster_resources().get("CPU") == 2
        rs = ResultStore(tmp_path / "ray.jsonl")
        st_ray = run_jobs(jobs, scenes, rs, CFG, workers="ray", progress=False)
    finally:
        ray.shutdown()
    assert st_pool["done"] == st_ray["done"] == 4 and st_ray["errors"] == 0
    a, b = _strip(pool.rows()), _strip(rs.rows())
    assert a == b
    assert all(r["score"] is not None for r in a.values())


@pytest.mark.slow
def test_ray_task_over_the_timeout_is_an_error_row_and_the_run_goes_on(tmp_path):
    """A hanging planner under Ray: its task is cancelled after the timeout (an error row),
    the other simulation's row is normal."""
    import os
    from pathlib import Path

    import test_benchmark_robustness  # noqa: F401 -- registers the row "test_hangs"

    tests_dir = str(Path(__file__).resolve().parent)
    scenes = [road_scene([], name="slow_a"), road_scene([], name="ok_b")]
    jobs = [Job("test_hangs", "log", 0, "slow_a"), Job("expert", "log", 1, "ok_b")]
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
             runtime_env={"env_vars": {"OMP_NUM_THREADS": "1", "PYTHONPATH": os.pathsep.join(
                 [tests_dir, str(Path(tests_dir).parent)])}})
    try:
        store = ResultStore(tmp_path / "ray.jsonl")
        st = run_jobs(jobs, scenes, store, CFG, workers="ray", progress=False, sim_timeout=20.0)
    finally:
        ray.shutdown()
    rows = {r["scenario"]: r for r in store.rows()}
    assert st["done"] == 2 and st["errors"] == 1, {k: r["error"] for k, r in rows.items()}
    assert rows["slow_a"]["error"].startswith("SimulationTimeout") and rows["slow_a"]["score"] is None
    assert rows["ok_b"]["error"] is None and rows["ok_b"]["score"] is not None
    # the hanging planner sleeps 120 s: its row ends at the timeout (the workers were warmed
    # before, so their imports do not count)
    assert 20.0 <= rows["slow_a"]["runtime_s"] < 60.0

"""The Ray path for real: a local 2-CPU cluster runs short simulations whose rows equal the
local process pool's (and the in-process run's)."""

import pytest
from test_sim_world import busy_scene, road_scene

from diffusearch.sim.benchmark import Job, RunConfig, run_jobs
from diffusearch.sim.store import ResultStore

ray = pytest.importorskip("ray")

CFG = RunConfig(duration_s=2.0, min_duration_s=2.0)
_VOLATILE = ("runtime_s", "planner_ms_mean", "planner_ms_max")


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

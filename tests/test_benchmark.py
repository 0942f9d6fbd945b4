"""Benchmark runner: JSONL store and resume, failures recorded, tables, CLI, hard split."""

import argparse
import json

import pytest
from worlds import busy_scene, road_scene

from diffusearch import rows as reg
from diffusearch.experiments.benchmark import (Job, RunConfig, _JobQueue, add_arguments, run,
                                               run_jobs)
from diffusearch.experiments.store import ResultStore
from diffusearch.experiments.tables import report

CFG = RunConfig(duration_s=2.0, min_duration_s=2.0)


def _scenes():
    return [busy_scene("busy_a"), road_scene([], name="empty_b")]


def _jobs(planners=("expert", "idm"), modes=("log",)):
    return [Job(p, m, i, s.name) for i, s in enumerate(_scenes()) for m in modes for p in planners]


def test_store_streams_and_resumes(tmp_path):
    store = ResultStore(tmp_path / "r.jsonl")
    scenes, jobs = _scenes(), _jobs()
    st = run_jobs(jobs[:2], scenes, store, CFG, workers=0, progress=False)
    assert st["done"] == 2 and len(store.rows()) == 2
    # an interrupted write leaves half a line: it is cut, the rest resumes
    with open(store.path, "a") as f:
        f.write('{"key": "half')
    store = ResultStore(store.path)
    assert len(store.rows()) == 2
    st = run_jobs(jobs, scenes, store, CFG, workers=0, progress=False)
    assert st["done"] == len(jobs) - 2 and st["skipped"] == 2
    rows = store.rows()
    assert sorted(r["key"] for r in rows) == sorted(j.key for j in jobs)
    for r in rows:
        assert r["error"] is None, r["traceback"]
        assert 0.0 <= r["score"] <= 1.0 and "no_ego_at_fault_collisions" in r["metrics"]
        assert r["runtime_s"] > 0 and r["planner_ms_mean"] > 0 and r["steps"] == 20
        assert 0 < r["planner_ms_median"] <= r["planner_ms_max"]
    assert run_jobs(jobs, scenes, store, CFG, workers=0, progress=False)["done"] == 0


class _Raises:
    def __init__(self):
        self.calls = 0

    def plan(self, scene):
        self.calls += 1
        if self.calls > 3:
            raise RuntimeError("planner exploded")
        from diffusearch.baselines import IDMPlanner

        return IDMPlanner().plan(scene)


def test_raising_planner_is_recorded_and_run_goes_on(tmp_path):
    try:
        reg.register("test_raises", _Raises)
    except ValueError:
        pass  # registered by an earlier run in this process
    store = ResultStore(tmp_path / "r.jsonl")
    jobs = _jobs(planners=("test_raises", "expert"))
    st = run_jobs(jobs, _scenes(), store, CFG, workers=0, progress=False)
    assert st["done"] == 4 and st["errors"] == 2
    rows = {r["key"]: r for r in store.rows()}
    bad = [r for r in rows.values() if r["planner"] == "test_raises"]
    assert all("RuntimeError: planner exploded" in r["error"] for r in bad)
    assert all("Traceback" in r["traceback"] and r["score"] is None for r in bad)
    good = [r for r in rows.values() if r["planner"] == "expert"]
    assert all(r["error"] is None and r["score"] is not None for r in good)
    md = report(list(rows.values()), ["synthetic"])
    assert "Failed simulations (2)" in md["tables.md"]


def test_unavailable_row_is_one_line():
    with pytest.raises(KeyError, match="unknown planner row"):
        reg.make_planner("nope")
    assert {"expert", "idm", "pdm_closed", "diffusearch"} <= set(reg.names())


def test_tables_aggregate_per_dataset_and_mode():
    rows = []
    for ds, mode, sc, hard in [("highD", "log", 1.0, None), ("highD", "log", 0.5, None),
                               ("SinD", "idm", 0.25, "turn_with_crossing_traffic")]:
        rows.append({"key": f"p|{mode}|{ds}{sc}|0", "planner": "p", "agents": mode,
                     "dataset": ds, "hard": hard, "score": sc, "error": None,
                     "metrics": {"no_ego_at_fault_collisions": sc}, "planner_ms_mean": 1.0})
    out = report(rows, ["highD", "SinD", "exiD"])
    lines = out["cls.csv"].splitlines()
    head = lines[0].split(",")
    vals = dict(zip(head, lines[1].split(",")))
    assert vals["highD CLS-NR"] == "75.0 (2)" and vals["SinD CLS-R"] == "25.0 (1)"
    assert vals["hard CLS-R"] == "25.0 (1)" and vals["hard CLS-NR"] == "-"
    assert "| p | NR | 75.0 |" in out["tables.md"]


def test_cli_synthetic_resume(tmp_path):
    p = argparse.ArgumentParser()
    add_arguments(p)
    argv = ["--planners", "expert,idm,diffusion_only", "--agents", "log", "--split", "synthetic",
            "--max-scenarios", "2", "--workers", "0", "--duration", "2", "--out",
            str(tmp_path / "b"), "--no-progress", "--save-rollouts"]
    assert run(p.parse_args(argv)) == 0
    rows = ResultStore(tmp_path / "b" / "results.jsonl").rows()
    assert len(rows) >= 2 * 2 and all(r["error"] is None for r in rows)
    assert (tmp_path / "b" / "tables.md").read_text().count("| expert |") == 2
    assert len(list((tmp_path / "b" / "rollouts").glob("*.npz"))) == len(rows)
    with pytest.raises(SystemExit, match="--resume"):
        run(p.parse_args(argv))
    assert run(p.parse_args(argv + ["--resume"])) == 0
    assert json.loads((tmp_path / "b" / "run.json").read_text())["done"] == 0


def test_hard_split_is_reproducible():
    from diffusearch.experiments.scenes import hard_reason, select

    scenes = [busy_scene("cut_in-3"), busy_scene("free_road-1")]
    assert hard_reason(scenes[0]) == "cut_in" and hard_reason(scenes[1]) is None
    a, _ = select(scenes, 1, seed=0, duration_s=2.0, min_duration_s=2.0)
    b, _ = select(scenes[::-1], 1, seed=0, duration_s=2.0, min_duration_s=2.0)
    assert [s.name for s in a] == [s.name for s in b]
    short = road_scene([], steps=20 + 30)
    kept, n_short = select([short], None)
    assert kept == [] and n_short == 1


def test_job_queue_hands_out_each_row_first_then_slowest_row_first():
    """Longest-first scheduling: one job of every row before any row's second (unknown cost
    counts as slowest), then the row with the larger mean runtime; ties keep the given order;
    a job put back runs next within its row."""
    jobs = [Job(p, "log", i, f"s{i}") for i in range(3) for p in ("fast", "slow")]
    q = _JobQueue(jobs)
    first = [q.pop(), q.pop()]
    assert [(j.planner, j.scene_index) for j in first] == [("fast", 0), ("slow", 0)]
    q.finished({"planner": "fast", "runtime_s": 1.0})
    q.finished({"planner": "slow", "runtime_s": 9.0})
    q.finished({"planner": "slow", "runtime_s": float("nan")})  # ignored: no usable time
    order = [q.pop() for _ in range(2)]
    assert [(j.planner, j.scene_index) for j in order] == [("slow", 1), ("slow", 2)]
    q.push_front(order[1])
    assert len(q) == 3 and q.pop() is order[1]
    assert [j.planner for j in (q.pop(), q.pop())] == ["fast", "fast"]
    with pytest.raises(IndexError):
        q.pop()

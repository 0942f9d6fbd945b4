"""Benchmark with the drivability-checker referee and the reactive-planner peer row."""

import argparse
import dataclasses
import sys

import numpy as np
import pytest
from worlds import const_speed, road_scene

from diffusearch.peers import PEERS_EXTRA_HINT
from diffusearch.experiments import agreement
from diffusearch import rows as reg
from diffusearch.experiments.benchmark import Job, RunConfig, add_arguments, run, run_jobs
from diffusearch.experiments.store import ResultStore

pytest.importorskip("commonroad_dc", reason="the referee needs the peers extra")

STEPS = 20 + 1 + 230


def _crash_scene():
    """A car parked 15 m ahead in the ego's lane; the logged ego drives through it at 10 m/s."""
    return road_scene([const_speed(15.0, 0.0, 0.0, STEPS)], name="parked_ahead")


def test_referee_fields_and_agreement_table(tmp_path):
    scenes = [_crash_scene(), road_scene([], name="empty_road")]
    cfg = RunConfig(duration_s=2.0, min_duration_s=2.0, referee=True)
    store = ResultStore(tmp_path / "r.jsonl")
    jobs = [Job("expert", "log", i, s.name) for i, s in enumerate(scenes)]
    assert run_jobs(jobs, scenes, store, cfg, workers=0, progress=False)["errors"] == 0
    rows = {r["scenario"]: r for r in store.rows()}
    crash, empty = rows["parked_ahead"], rows["empty_road"]
    # bumper gap 15 - (4.7 + 4.5) / 2 = 10.4 m closes at 10 m/s: first contact at step 11
    assert crash["referee"]["first_collision_step"] == 11
    assert crash["ours"]["first_collision_step"] == 11
    assert crash["referee"]["build_s"] > 0 and crash["referee"]["check_s"] > 0
    assert empty["referee"]["first_collision_step"] == -1
    assert empty["referee"]["first_offroad_step"] == -1
    assert empty["ours"]["first_collision_step"] is None
    both = list(rows.values())
    h, body = agreement.confusion(both)
    table = {line[0]: dict(zip(h, line)) for line in body}
    assert table["collision (any)"]["both"] == "1" and table["collision (any)"]["neither"] == "1"
    assert table["collision (at fault)"]["both"] == "1"  # driving into a parked car: at fault
    assert table["off road (DAC)"]["neither"] == "2"
    assert agreement.disagreements(both) == []
    md = agreement.report(both)
    assert "| collision (any) | 1 | 0 | 0 | 1 | 2 | 100.0 | 1 |" in md["referee.md"]
    assert md["referee.csv"].splitlines()[0].startswith("question,both,ours only")


def test_referee_detects_what_our_tolerance_forgives(tmp_path):
    """Ego 0.2 m past the road edge: inside our 0.3 m DAC tolerance, off road for the referee."""
    scene = road_scene([], name="edge")
    y = np.full(STEPS, 3.5 + 1.75 - 0.95 + 0.2)  # box side 0.2 m past the left edge of lane 2
    scene = dataclasses.replace(scene, ego=dataclasses.replace(scene.ego, y=y[None]))
    store = ResultStore(tmp_path / "r.jsonl")
    cfg = RunConfig(duration_s=2.0, min_duration_s=2.0, referee=True)
    run_jobs([Job("expert", "log", 0, "edge")], [scene], store, cfg, workers=0, progress=False)
    (row,) = store.rows()
    assert row["error"] is None, row["traceback"]
    assert row["ours"]["drivable_area_compliance"] == 1.0
    assert row["referee"]["first_offroad_step"] >= 0
    (d,) = [d for d in agreement.disagreements([row]) if d["question"] == "off road (DAC)"]
    assert d["referee"] and not d["ours"]


def test_missing_extra_is_named_in_one_line_and_the_run_goes_on(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "commonroad_rp", None)  # import fails like a missing package
    # with the peers extra, commonroad_rp is the one missing; without it (pip install -e
    # ".[test]") the first of its packages the row imports is named instead
    with pytest.raises(reg.PlannerUnavailable,
                       match=r"commonroad_(rp|clcs|route_planner) is not installed") as err:
        reg.make_planner("reactive_planner")
    assert PEERS_EXTRA_HINT in str(err.value)
    p = argparse.ArgumentParser()
    add_arguments(p)
    argv = ["--planners", "expert,reactive_planner", "--agents", "log", "--split", "synthetic",
            "--max-scenarios", "1", "--workers", "0", "--duration", "2", "--out",
            str(tmp_path / "b"), "--no-progress"]
    assert run(p.parse_args(argv)) == 0
    out = capsys.readouterr().out
    skip = [ln for ln in out.splitlines() if "reactive_planner" in ln and "skipping" in ln]
    assert len(skip) == 1 and "pip install" in skip[0]
    rows = ResultStore(tmp_path / "b" / "results.jsonl").rows()
    assert rows and {r["planner"] for r in rows} == {"expert"}
    assert all("referee" in r for r in rows)  # the referee is on by default
    assert (tmp_path / "b" / "referee.csv").exists()
    assert "Referee agreement" in (tmp_path / "b" / "tables.md").read_text()


def test_no_referee_flag(tmp_path):
    p = argparse.ArgumentParser()
    add_arguments(p)
    argv = ["--planners", "expert", "--agents", "log", "--split", "synthetic",
            "--max-scenarios", "1", "--workers", "0", "--duration", "2",
            "--out", str(tmp_path / "b"), "--no-progress", "--no-referee"]
    assert run(p.parse_args(argv)) == 0
    rows = ResultStore(tmp_path / "b" / "results.jsonl").rows()
    assert rows and all("referee" not in r for r in rows)
    assert not (tmp_path / "b" / "referee.csv").exists()


@pytest.mark.slow
def test_reactive_planner_row_runs_one_short_simulation(tmp_path):
    pytest.importorskip("commonroad_rp", reason="install the peers extra")
    scene = road_scene([const_speed(40.0, 0.0, 5.0, STEPS)], name="slow_lead")
    store = ResultStore(tmp_path / "r.jsonl")
    cfg = RunConfig(duration_s=2.0, min_duration_s=2.0, referee=True)
    run_jobs([Job("reactive_planner", "log", 0, scene.name)], [scene], store, cfg, workers=0,
             progress=False)
    (row,) = store.rows()
    assert row["error"] is None, row["traceback"]
    assert row["steps"] == 20 and row["planner_ms_mean"] > 1.0  # it really plans each cycle
    assert row["referee"]["first_collision_step"] == -1
    assert row["ours"]["first_collision_step"] is None
    assert row["metrics"]["ego_progress_along_expert_route"] > 0.5 and row["score"] > 0.5

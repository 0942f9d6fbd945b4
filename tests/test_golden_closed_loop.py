"""Golden closed-loop metrics: seeded synthetic scenarios x baseline rows, scored as the benchmark
scores them, against stored values in ``tests/golden/closed_loop.json``.

Each case simulates one synthetic scene (:func:`diffusearch.synthetic.make_scenario`, fixed seed)
with one planner row (:func:`diffusearch.rows.make_planner`: "idm", "pdm_closed",
"cv_mcts"; no trained model needed) in closed loop
(:func:`diffusearch.sim.simulator.simulate`, log-replay agents, and reactive IDM agents on one
scene), scores it with :func:`diffusearch.metrics.evaluate` (``.scores``, as
``diffusearch.experiments.benchmark._run_job`` does) and compares every nuPlan metric and the scenario
score (abs 1e-6) and the final ego state x, y, heading, speed (abs 1e-4) to the goldens. Any
change of closed-loop behaviour (planner, tracker, simulator, agents, metrics) fails here.

When a change of behaviour is intended, regenerate the goldens and review the JSON diff::

    DIFFUSEARCH_UPDATE_GOLDEN=1 python -m pytest tests/test_golden_closed_loop.py

(with ``-k`` only the selected cases are rewritten; the others stay as they are).

Every case was run twice in one process before its goldens were recorded: all rows are
bit-deterministic (planning is seeded per step by ``simulate``). "cv_mcts" runs 4 s instead of
8 s to keep the module near a minute on one core (its first plan on a new map builds the map's
caches, several seconds).
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np
import pytest

from diffusearch.metrics import evaluate
from diffusearch.rows import make_planner
from diffusearch.sim.simulator import simulate
from diffusearch.synthetic import make_scenario

GOLDEN = Path(__file__).parent / "golden" / "closed_loop.json"
UPDATE = os.environ.get("DIFFUSEARCH_UPDATE_GOLDEN") == "1"
METRIC_ABS = 1e-6
EGO_ABS = 1e-4
EGO_FIELDS = ("x", "y", "heading", "speed")

SCENES = (("lead_brake", 1), ("cut_in", 2), ("merge_gap", 3))
REACTIVE_SCENE = ("merge_gap", 3)  # also simulated with reactive IDM agents
ROWS = {"idm": 8.0, "pdm_closed": 8.0, "cv_mcts": 4.0}  # row -> simulated duration [s]
SIM_SEED = 0

CASES = [(row, kind, seed, "log") for row in ROWS for kind, seed in SCENES] + \
        [(row, *REACTIVE_SCENE, "idm") for row in ROWS]


def _key(row: str, kind: str, seed: int, agents: str) -> str:
    return f"{row}/{kind}/seed{seed}/{agents}"


def _json_float(v: float):
    return None if math.isnan(v) else float(v)  # JSON has no NaN; None stands for it


@pytest.fixture(scope="module")
def scenes():
    """One scene object per (kind, seed), shared by the rows (its map caches are reused)."""
    cache = {}

    def get(kind: str, seed: int):
        if (kind, seed) not in cache:
            cache[(kind, seed)] = make_scenario(kind, seed=seed)
        return cache[(kind, seed)]

    return get


@pytest.fixture(scope="module")
def golden():
    """The stored goldens; in update mode the module's results are merged in and written."""
    stored = json.loads(GOLDEN.read_text()) if GOLDEN.exists() else {}
    new: dict = {}
    yield stored, new
    if UPDATE and new:
        cases = {**stored.get("cases", {}), **new}
        out = {"about": "tests/test_golden_closed_loop.py; regenerate with "
                        "DIFFUSEARCH_UPDATE_GOLDEN=1 python -m pytest "
                        "tests/test_golden_closed_loop.py",
               "cases": dict(sorted(cases.items()))}
        GOLDEN.parent.mkdir(parents=True, exist_ok=True)
        GOLDEN.write_text(json.dumps(out, indent=1) + "\n")


def _run(row: str, kind: str, seed: int, agents: str, scenes) -> dict:
    ro = simulate(scenes(kind, seed), make_planner(row), agents=agents, duration_s=ROWS[row],
                  seed=SIM_SEED, planner_name=row)
    scores = evaluate(ro).scores
    return {"duration_s": ROWS[row], "samples": len(ro.ego),
            "metrics": {k: _json_float(v) for k, v in sorted(scores.items())},
            "final_ego": {f: float(v) for f, v in zip(EGO_FIELDS, np.asarray(ro.ego[-1]))}}


def _close(got, want, tol: float) -> bool:
    if got is None or want is None:
        return got is None and want is None
    return abs(got - want) <= tol


@pytest.mark.parametrize("row,kind,seed,agents", CASES,
                         ids=[_key(*c).replace("/", "-") for c in CASES])
def test_closed_loop_matches_golden(row, kind, seed, agents, scenes, golden):
    stored, new = golden
    key = _key(row, kind, seed, agents)
    got = _run(row, kind, seed, agents, scenes)
    if UPDATE:
        new[key] = got
        return
    want = stored.get("cases", {}).get(key)
    assert want is not None, (f"no golden for {key} in {GOLDEN}; regenerate with "
                              "DIFFUSEARCH_UPDATE_GOLDEN=1 python -m pytest "
                              "tests/test_golden_closed_loop.py")
    assert got["samples"] == want["samples"], f"{key}: simulated samples"
    assert got["metrics"].keys() == want["metrics"].keys(), f"{key}: metric names"
    bad = [f"{k}: {got['metrics'][k]!r} != golden {want['metrics'][k]!r}"
           for k in want["metrics"] if not _close(got["metrics"][k], want["metrics"][k],
                                                   METRIC_ABS)]
    bad += [f"final ego {f}: {got['final_ego'][f]!r} != golden {want['final_ego'][f]!r}"
            for f in EGO_FIELDS if not _close(got["final_ego"][f], want["final_ego"][f],
                                              EGO_ABS)]
    assert not bad, f"{key} differs from {GOLDEN.name}:\n  " + "\n  ".join(bad)

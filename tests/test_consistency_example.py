"""examples/consistency.py runs end to end on a tiny setting and its numbers are consistent."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
REFINERS = ("none", "mcts", "casadi", "pluto")


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    out = tmp_path_factory.mktemp("consistency")
    env = dict(os.environ, MALLOC_MMAP_THRESHOLD_="1000000000", PYTHONPATH=str(ROOT))
    proc = subprocess.run(
        [sys.executable, str(ROOT / "examples" / "consistency.py"), "--n", "2", "--seed", "0",
         "--simulations", "16", "--casadi-max-iter", "15", "--figure-scenes", "2",
         "--no-progress", "--out", str(out)],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    with open(out / "consistency.json") as f:
        doc = json.load(f)
    with open(out / "consistency.csv") as f:
        rows = list(csv.DictReader(f))
    return out, proc.stdout, doc, rows


@pytest.mark.slow
def test_outputs_exist_and_table_is_printed(result):
    out, stdout, doc, rows = result
    assert (out / "consistency.png").stat().st_size > 10_000
    assert "ΔL2" in stdout and all(f"| {n} |" in stdout for n in REFINERS)
    assert doc["scenes"] == 2 and set(doc["summary"]) == set(REFINERS)
    shipped = ROOT / "diffusearch" / "model" / "weights" / "diffusion_model.safetensors"
    assert doc["proposal"] == ("model" if shipped.is_file() else "constant_velocity")
    assert len(rows) == 2 * len(REFINERS)


@pytest.mark.slow
def test_numbers_are_consistent(result):
    out, stdout, doc, rows = result
    s = doc["summary"]
    # the reference refiner returns the proposal: zero deviation
    assert s["none"]["dl2_m_mean"] == 0.0 and s["none"]["dspeed_mps_mean"] == 0.0
    assert s["none"]["dheading_rad_mean"] == 0.0
    for name in REFINERS:
        mine = [r for r in rows if r["refiner"] == name]
        # the JSON summary is the mean of the CSV rows
        dl2 = np.array([float(r["dl2_m"]) for r in mine])
        assert s[name]["dl2_m_mean"] == pytest.approx(dl2.mean(), rel=1e-9, abs=1e-12)
        assert s[name]["dl2_m_std"] == pytest.approx(dl2.std(), rel=1e-9, abs=1e-12)
        obj = np.array([float(r["objective"]) for r in mine])
        assert s[name]["objective_mean"] == pytest.approx(obj.mean(), rel=1e-9)
        assert np.all(obj >= 0)
        for k in ("collision_predicted_rate", "collision_recorded_rate",
                  "drivable_violation_rate"):
            assert 0.0 <= s[name][k] <= 1.0
        assert 0 < s[name]["runtime_median_s"] <= s[name]["runtime_p90_s"]
    # every refiner starts from the same proposal: the "none" rows' objectives are the proposal's,
    # and a refiner that optimises the shared objective is never worse on it
    by = {(r["scene"], r["refiner"]): float(r["objective"]) for r in rows}
    for scene in {r["scene"] for r in rows}:
        assert by[(scene, "casadi")] <= by[(scene, "none")] + 1e-9

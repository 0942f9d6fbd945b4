"""The decision benchmark: bootstrap intervals, paired differences, failure taxonomy, one command."""

import argparse
import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from diffusearch.metrics.nuplan import MULTIPLIERS, WEIGHTS, scenario_score
from diffusearch.experiments import decision


def _row(planner, scenario, score, mode="log", dataset="highD", hard=None, **metrics):
    m = {k: 1.0 for k in (*MULTIPLIERS, *WEIGHTS)}
    m.update(metrics)
    return {"key": f"{planner}|{mode}|{scenario}|0", "planner": planner, "agents": mode,
            "scenario": scenario, "dataset": dataset, "hard": hard, "score": score,
            "error": None, "metrics": m, "ours": {"collisions": []}}


def test_bootstrap_interval_contains_the_mean_and_narrows_with_more_scenes():
    rng = np.random.default_rng(1)
    few, many = rng.uniform(size=8), rng.uniform(size=800)
    m, lo, hi = decision.bootstrap_mean(few)
    assert lo < m < hi and m == pytest.approx(few.mean())
    _, lo2, hi2 = decision.bootstrap_mean(many)
    assert hi2 - lo2 < 0.5 * (hi - lo)
    assert decision.bootstrap_mean([0.7, 0.7, 0.7])[1:] == pytest.approx((0.7, 0.7))


metric_values = st.sampled_from([0.0, 0.5, 1.0])
weighted_values = st.floats(0.0, 1.0)


@settings(max_examples=200, deadline=None)
@given(st.tuples(*[metric_values] * len(MULTIPLIERS)),
       st.tuples(*[weighted_values] * len(WEIGHTS)))
def test_losses_split_one_minus_score_exactly(mult, weighted):
    m = dict(zip(MULTIPLIERS, mult)) | dict(zip(WEIGHTS, weighted))
    lost = decision.losses(m)
    assert all(v >= -1e-12 for v in lost.values())
    assert sum(lost.values()) == pytest.approx(1.0 - scenario_score(m), abs=1e-9)
    if mult[0] == 0.0:  # an at-fault collision takes everything; later terms lose nothing
        assert lost[MULTIPLIERS[0]] == 1.0 and sum(lost.values()) == pytest.approx(1.0)


def test_paired_difference_sees_a_consistent_gap_that_unpaired_means_hide():
    rows = []
    for i in range(30):  # scene difficulty varies a lot; b is always 0.05 better
        base = 0.2 + 0.6 * (i % 5) / 4
        rows += [_row("a", f"s{i}", base), _row("b", f"s{i}", base + 0.05)]
    h, r = decision.paired_table(rows, ["all"], ["log"], [("b", "a")])
    cell = r[0][1]
    m, lo, hi = [float(x) for x in cell.split(" (")[0].replace("[", "").replace("]", "")
                 .replace(",", "").split()]
    assert m == pytest.approx(5.0) and lo == pytest.approx(5.0) and hi == pytest.approx(5.0)
    _, r_ci = decision.cls_ci_table(rows, ["all"], ["log"], ["a", "b"])
    lo_b = float(r_ci[1][1].split("[")[1].split(",")[0])
    hi_a = float(r_ci[0][1].split(", ")[1].split("]")[0])
    assert lo_b < hi_a  # the unpaired intervals overlap: only pairing decides


def test_taxonomy_counts_cuts_and_names_the_cause():
    crash = _row("p", "s1", 0.0, no_ego_at_fault_collisions=0.0)
    crash["ours"]["collisions"] = [{"type": "ACTIVE_FRONT", "at_fault": True},
                                   {"type": "STOPPED_EGO", "at_fault": False}]
    off = _row("p", "s2", 0.0, drivable_area_compliance=0.0)
    slow = _row("p", "s3", 0.75, ego_progress_along_expert_route=0.2)
    h, r = decision.taxonomy_table([crash, off, slow], ["p"], ["log"])
    line = dict(zip(h, r[0]))
    assert line["NC<1 (types)"] == "1 (ACTIVE_FRONT 1)" and line["DAC=0"] == "1"
    assert line["MP=0"] == "0" and line["n"] == "3"
    assert float(line["lost NC"]) == pytest.approx(100 / 3, abs=0.05)
    assert float(line["lost EP"]) == pytest.approx(100 * 5 * 0.8 / 16 / 3, abs=0.05)
    assert decision.cause(crash) == "at-fault collision (ACTIVE_FRONT)"
    assert decision.cause(off) == "off the drivable area"
    assert decision.cause(slow).startswith("weighted: EP")
    assert [w["scenario"] for w in decision.worst([crash, off, slow], "p", 2)] == ["s1", "s2"]


@pytest.mark.slow
def test_decide_command_runs_every_row_on_two_scenes(tmp_path, monkeypatch):
    p = argparse.ArgumentParser()
    decision.add_arguments(p)
    out = tmp_path / "d"
    args = p.parse_args(["--split", "synthetic", "--per-dataset", "2", "--hard", "0",
                         "--workers", "0", "--duration", "2", "--out", str(out),
                         "--no-progress", "--render-worst", "1", "--section",
                         str(tmp_path / "doc.md")])
    assert decision.run(args) == 0
    rows = [json.loads(x) for x in (out / "results.jsonl").read_text().splitlines()]
    assert len(rows) == 2 * 2 * len(decision.DECISION_ROWS)
    assert all(r["error"] is None for r in rows), [r["traceback"] for r in rows if r["error"]]
    md = (out / "decision.md").read_text()
    for name in decision.DECISION_ROWS:
        assert f"| {name} |" in md
    assert "diffusearch - pdm_closed" in md and "Failure taxonomy" in md
    assert len(list((out / "worst").glob("*/*.png"))) == len(decision.DECISION_ROWS)
    assert "<!-- decision:begin -->" in (tmp_path / "doc.md").read_text()

    def drawn_again(*a, **k):
        raise AssertionError("a render newer than its rollout was drawn again")

    monkeypatch.setattr(decision, "render", drawn_again)
    kept = decision.render_worst(rows, decision.DECISION_ROWS, out / "rollouts", out / "worst", 1)
    assert len(kept) == len(decision.DECISION_ROWS)


def test_interleave_makes_every_prefix_balanced():
    class S:
        def __init__(self, ds, i):
            self.dataset, self.name = ds, f"{ds}{i}"

    scenes = [S("a", i) for i in range(3)] + [S("b", i) for i in range(2)] + [S("c", 0)]
    out = decision.interleave(scenes)
    assert [s.name for s in out] == ["a0", "b0", "c0", "a1", "b1", "a2"]
    assert sorted(s.name for s in out) == sorted(s.name for s in scenes)


def test_report_only_tabulates_without_simulating(tmp_path):
    p = argparse.ArgumentParser()
    decision.add_arguments(p)
    out = tmp_path / "d"
    out.mkdir()
    (out / "results.jsonl").write_text(json.dumps(_row("idm", "free_road-s0", 0.5)) + "\n")
    args = p.parse_args(["--split", "synthetic", "--per-dataset", "1", "--hard", "0",
                         "--planners", "idm", "--agents", "log", "--workers", "0",
                         "--out", str(out), "--no-progress", "--render-worst", "0",
                         "--report-only", "--duration", "2", "--section",
                         str(tmp_path / "doc.md"), "--section-name", "decision-b"])
    (tmp_path / "doc.md").write_text("<!-- decision:begin -->\nkept\n<!-- decision:end -->\n")
    assert decision.run(args) == 0
    rows = (out / "results.jsonl").read_text().splitlines()
    assert len(rows) == 1  # nothing was simulated
    assert "Simulations per row: idm" in (out / "decision.md").read_text()
    doc = (tmp_path / "doc.md").read_text()
    assert "kept" in doc and "<!-- decision-b:begin -->" in doc  # the named block, the other kept
    assert "Simulations per row: idm" in doc.split("<!-- decision-b:begin -->")[1]


def test_header_names_the_commit_of_rows_resumed_with_newer_code():
    _row_commits = decision._row_commits
    first = "abc1234, simulations started 2026-01-01 00:00 UTC"
    same = [{"planner": "idm"}, {"planner": "pdm_closed", "code": "abc1234"}]
    assert _row_commits(same, ["idm", "pdm_closed"], first) == ""
    mixed = same + [{"planner": "diffusearch", "code": "def5678"}]
    line = _row_commits(mixed, ["idm", "pdm_closed", "diffusearch"], first)
    assert "idm abc1234" in line and "diffusearch def5678" in line
    both = mixed + [{"planner": "diffusearch", "code": "abc1234"}]
    assert "diffusearch abc1234 + def5678" in _row_commits(both, ["diffusearch"], first)


def test_timing_table_takes_step_medians_and_pairs_them_by_simulation(tmp_path):
    rows = []
    for i, (base, variant) in enumerate([(100.0, 80.0), (120.0, 90.0), (90.0, 99.0)]):
        rows.append(dict(_row("diffusearch", f"s{i}", 1.0), planner_ms_median=base))
        rows.append(dict(_row("diffusearch_fast", f"s{i}", 1.0), planner_ms_median=variant))
    rows.append(dict(_row("diffusearch_fast", "only_here", 1.0), planner_ms_median=1.0))
    # a row stored before planner_ms_median existed: read from its rollout, first step left out
    old = _row("pdm_closed", "s0", 1.0)
    stem = decision.rollout_path(tmp_path, old["key"])
    stem.parent.mkdir(parents=True, exist_ok=True)
    stem.with_suffix(".json").write_text(json.dumps({"info": {"planner_runtime_s": [9.0, 0.02,
                                                                                   0.01, 0.03]}}))
    rows.append(old)
    header, table = decision.timing_table(rows, ["pdm_closed", "diffusearch", "diffusearch_fast"],
                                          [("diffusearch_fast", "diffusearch"),
                                           ("diffusearch", "pdm_closed")], tmp_path)
    by = {r[0]: dict(zip(header, r)) for r in table}
    assert by["pdm_closed"]["median ms per step"] == "20.0"
    assert by["diffusearch"]["simulations"] == "3" and by["diffusearch"]["median ms per step"] == "100.0"
    ratio = by["diffusearch_fast"]["paired ratio"]  # 0.8, 0.75, 1.1 over the 3 shared scenes
    assert ratio.startswith("/ diffusearch: 0.80 [") and ratio.endswith("(3)")
    assert by["diffusearch"]["paired ratio"].startswith("/ pdm_closed: 5.00 ")
    assert decision.step_ms(_row("idm", "x", 1.0)) is None  # no median, no rollout dir


def test_every_variant_row_is_paired_with_its_base():
    rows = ["pdm_closed", "diffusion_mcts", "diffusearch", "diffusearch_direction",
            "diffusion_mcts_route_set", "diffusearch_no_comfort", "idm"]
    assert decision.variant_pairs(rows) == [
        ("diffusearch", "diffusion_mcts"), ("diffusearch_direction", "diffusearch"),
        ("diffusion_mcts_route_set", "diffusion_mcts"), ("diffusearch_no_comfort", "diffusearch")]
    assert decision.variant_pairs(["diffusearch_direction", "pdm_closed"]) == []


def test_rescore_scores_the_stored_rollouts_again_and_keeps_what_it_cannot_read(tmp_path):
    p = argparse.ArgumentParser()
    decision.add_arguments(p)
    out = tmp_path / "d"
    common = ["--split", "synthetic", "--per-dataset", "2", "--hard", "0", "--planners", "idm",
              "--agents", "log", "--workers", "0", "--duration", "2", "--out", str(out),
              "--no-progress", "--render-worst", "0"]
    assert decision.run(p.parse_args(common)) == 0
    store = out / "results.jsonl"
    rows = [json.loads(x) for x in store.read_text().splitlines()]
    simulated = {r["key"]: r["score"] for r in rows}
    rows[0]["score"], rows[0]["metrics"]["score"] = -1.0, -1.0  # a stale score
    lost = dict(rows[1], key=rows[1]["key"].replace("|0", "|7"), score=0.25)  # no rollout
    store.write_text("".join(json.dumps(r) + "\n" for r in [*rows, lost]))
    assert decision.run(p.parse_args([*common, "--rescore"])) == 0
    again = {r["key"]: r for r in map(json.loads, store.read_text().splitlines())}
    assert {k: again[k]["score"] for k in simulated} == simulated  # the rollouts' own scores
    assert all(again[k]["scored"] for k in simulated)
    assert again[lost["key"]]["score"] == 0.25 and "rescore_error" in again[lost["key"]]
    assert '"score": -1.0' in (out / "results.before_rescore.jsonl").read_text()
    assert "Scored again from the stored rollouts" in (out / "decision.md").read_text()


def test_the_recorded_command_reproduces_the_split_and_the_simulations():
    p = argparse.ArgumentParser()
    decision.add_arguments(p)
    default = decision.command_line(p.parse_args([]))
    assert "--seed" not in default and "--agents" not in default and "--duration" not in default
    cmd = decision.command_line(p.parse_args(["--seed", "1", "--agents", "log", "--duration", "8",
                                              "--max-scenes", "30", "--planners", "idm"]))
    for part in ("--seed 1", "--agents log", "--duration 8", "--max-scenes 30", "--planners idm"):
        assert part in cmd
    assert p.parse_args(cmd.split()[2:]) == p.parse_args(["--seed", "1", "--agents", "log",
                                                          "--duration", "8", "--max-scenes",
                                                          "30", "--planners", "idm"])

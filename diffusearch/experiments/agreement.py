"""Referee agreement: our collision / drivable-area metrics vs commonroad-drivability-checker.

Rows come from the benchmark store (:mod:`diffusearch.experiments.benchmark`); each simulated row holds
``ours`` (from :func:`diffusearch.metrics.evaluate` details) and ``referee`` (from
:func:`diffusearch.peers.referee.referee_rollout`). Three binary questions per rollout:

=================== ======================================== ==================================
question             ours                                     referee
=================== ======================================== ==================================
collision (any)      any collision record                     first_collision_step >= 0
collision (at fault) an at-fault collision record             first_collision_step >= 0
off road             drivable_area_compliance == 0            first_offroad_step >= 0
=================== ======================================== ==================================
"""

from __future__ import annotations

from diffusearch.experiments.tables import markdown, to_csv

QUESTIONS = (  # (label, ours(row) -> bool, referee(row) -> bool)
    ("collision (any)", lambda r: r["ours"]["first_collision_step"] is not None,
     lambda r: r["referee"]["first_collision_step"] >= 0),
    ("collision (at fault)", lambda r: r["ours"]["first_at_fault_step"] is not None,
     lambda r: r["referee"]["first_collision_step"] >= 0),
    ("off road (DAC)", lambda r: r["ours"]["drivable_area_compliance"] == 0.0,
     lambda r: r["referee"]["first_offroad_step"] >= 0),
)
HEADER = ["question", "both", "ours only", "referee only", "neither", "n", "agreement %",
          "same first step (of both)"]


def refereed(rows: list[dict]) -> list[dict]:
    """Rows that have both our details and a referee verdict."""
    return [r for r in rows if not r.get("error") and r.get("referee") and r.get("ours")]


def confusion(rows: list[dict]) -> tuple[list[str], list[list[str]]]:
    """Header and one row per question: counts of (ours, referee) = (1,1), (1,0), (0,1), (0,0)."""
    rows = refereed(rows)
    out = []
    for label, ours, ref in QUESTIONS:
        c = {(a, b): 0 for a in (True, False) for b in (True, False)}
        same = 0
        for r in rows:
            a, b = bool(ours(r)), bool(ref(r))
            c[(a, b)] += 1
            same += a and b and _our_step(r, label) == _ref_step(r, label)
        n = len(rows)
        agree = c[(True, True)] + c[(False, False)]
        out.append([label, str(c[(True, True)]), str(c[(True, False)]), str(c[(False, True)]),
                    str(c[(False, False)]), str(n), f"{100.0 * agree / n:.1f}" if n else "-",
                    str(same)])
    return HEADER, out


def disagreements(rows: list[dict]) -> list[dict]:
    """One record per (row, question) where ours and the referee differ (at-fault omitted when
    the any-collision question already differs the same way)."""
    out = []
    for r in refereed(rows):
        for label, ours, ref in QUESTIONS:
            a, b = bool(ours(r)), bool(ref(r))
            if a == b:
                continue
            out.append({"key": r["key"], "question": label, "ours": a, "referee": b,
                        "ours_step": _our_step(r, label), "referee_step": _ref_step(r, label),
                        "planner": r["planner"], "agents": r["agents"], "scenario": r["scenario"],
                        "dataset": r.get("dataset")})
    return out


def _our_step(r: dict, label: str):
    o = r["ours"]
    steps = {"collision (any)": o["first_collision_step"],
             "collision (at fault)": o["first_at_fault_step"]}
    return steps.get(label, o.get("first_dac_violation_step"))


def _ref_step(r: dict, label: str) -> int:
    ref = r["referee"]
    off = label.startswith("off road")
    return ref["first_offroad_step"] if off else ref["first_collision_step"]


def report(rows: list[dict]) -> dict[str, str]:
    """{"referee.md": confusion table + disagreement list, "referee.csv": confusion table}."""
    h, body = confusion(rows)
    ref = refereed(rows)
    build = sorted(r["referee"]["build_s"] for r in ref)
    check = sorted(r["referee"]["check_s"] for r in ref)
    md = ("## Referee agreement (ours vs commonroad-drivability-checker; rollouts)\n\n"
          + markdown(h, body))
    if ref:
        md += (f"\nReferee time per rollout (median): build {1e3 * build[len(build) // 2]:.1f} ms, "
               f"check {1e3 * check[len(check) // 2]:.2f} ms ({len(ref)} rollouts).\n")
    dis = disagreements(rows)
    if dis:
        md += f"\n### Disagreements ({len(dis)})\n\n"
        md += "".join(f"- `{d['key']}` {d['question']}: ours {d['ours']} (step {d['ours_step']}), "
                      f"referee {d['referee']} (step {d['referee_step']})\n" for d in dis)
    return {"referee.md": md, "referee.csv": to_csv(h, body)}

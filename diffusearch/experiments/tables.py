"""Benchmark tables from store rows: CLS-NR / CLS-R per dataset and hard split, and the
metric breakdown, as markdown and CSV (scores are 100 x the mean over scenarios, as papers)."""

from __future__ import annotations

import csv
import io

import numpy as np

BREAKDOWN = (  # (column, metric name in diffusearch.metrics.run_metrics)
    ("NC", "no_ego_at_fault_collisions"), ("DAC", "drivable_area_compliance"),
    ("DDC", "driving_direction_compliance"), ("MP", "ego_is_making_progress"),
    ("EP", "ego_progress_along_expert_route"), ("TTC", "time_to_collision_within_bound"),
    ("SL", "speed_limit_compliance"), ("C", "ego_is_comfortable"),
)
MODE_LABEL = {"log": "NR", "idm": "R"}


def _mean(xs) -> float | None:
    xs = [x for x in xs if x is not None]
    return float(np.mean(xs)) if xs else None


def _fmt(x, scale=100.0, nd=1) -> str:
    return "-" if x is None else f"{scale * x:.{nd}f}"


def _ok(rows):
    return [r for r in rows if not r.get("error") and r.get("score") is not None]


def cls_table(rows: list[dict], datasets: list[str]) -> tuple[list[str], list[list[str]]]:
    """Header and rows: planner, then CLS-NR/CLS-R per dataset, hard, all; with counts."""
    groups = list(datasets) + ["hard", "all"]
    modes = sorted({r["agents"] for r in rows}, key=lambda m: list(MODE_LABEL).index(m)
                   if m in MODE_LABEL else 9)
    header = ["planner"] + [f"{g} CLS-{MODE_LABEL.get(m, m)}" for g in groups for m in modes]
    header += ["n", "errors"]
    out = []
    for p in dict.fromkeys(r["planner"] for r in rows):
        pr = [r for r in rows if r["planner"] == p]
        line = [p]
        for g in groups:
            for m in modes:
                sel = [r for r in _ok(pr) if r["agents"] == m and (
                    g == "all" or (g == "hard" and r.get("hard")) or r.get("dataset") == g)]
                v = _mean([r["score"] for r in sel])
                line.append(f"{_fmt(v)} ({len(sel)})" if sel else "-")
        line += [str(len(_ok(pr))), str(len(pr) - len(_ok(pr)))]
        out.append(line)
    return header, out


def breakdown_table(rows: list[dict]) -> tuple[list[str], list[list[str]]]:
    """Header and rows: planner x agent mode, score and each CLS component (mean x 100)."""
    header = ["planner", "agents", "score"] + [c for c, _ in BREAKDOWN] + ["n", "planner ms"]
    out = []
    planners = list(dict.fromkeys(r["planner"] for r in rows))
    order = list(MODE_LABEL)
    keys = sorted(dict.fromkeys((r["planner"], r["agents"]) for r in rows),
                  key=lambda k: (planners.index(k[0]), order.index(k[1]) if k[1] in order else 9))
    for p, m in keys:
        sel = [r for r in _ok(rows) if r["planner"] == p and r["agents"] == m]
        line = [p, MODE_LABEL.get(m, m), _fmt(_mean([r["score"] for r in sel]))]
        line += [_fmt(_mean([r["metrics"].get(k) for r in sel])) for _, k in BREAKDOWN]
        line += [str(len(sel)), _fmt(_mean([r.get("planner_ms_mean") for r in sel]), 1.0, 2)]
        out.append(line)
    return header, out


def markdown(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def to_csv(header: list[str], rows: list[list[str]]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(header)
    w.writerows(rows)
    return buf.getvalue()


def report(rows: list[dict], datasets: list[str]) -> dict[str, str]:
    """{"tables.md": ..., "cls.csv": ..., "breakdown.csv": ..., "errors.md": ...}."""
    h1, r1 = cls_table(rows, datasets)
    h2, r2 = breakdown_table(rows)
    errs = [r for r in rows if r.get("error")]
    md = ("## Closed-loop score (100 x mean CLS; scenarios in parentheses)\n\n" + markdown(h1, r1)
          + "\n## Metric breakdown (100 x mean)\n\n" + markdown(h2, r2))
    err_md = "".join(f"- `{r['key']}`: {r['error']}\n" for r in errs)
    if errs:
        md += f"\n## Failed simulations ({len(errs)})\n\n" + err_md
    return {"tables.md": md, "cls.csv": to_csv(h1, r1), "breakdown.csv": to_csv(h2, r2)}

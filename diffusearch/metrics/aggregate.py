"""Mean CLS and metric breakdown over scenario rows (spec NUPLAN_METRICS.md section 1).

A row is a flat dict with the grouping keys (e.g. ``planner``, ``agents``, ``split``) and the
output of :func:`diffusearch.metrics.run_metrics` (every component and ``score``); rows of the
benchmark store (metrics nested under ``"metrics"``) are accepted as well. A row whose
``score`` is missing or NaN, or that carries an ``error``, is a failed scenario: like nuPlan it
contributes no value to the means, and is counted in ``failed``.

    table = aggregate(rows, by=("planner", "split"))
    print(to_markdown(table, by=("planner", "split")))
"""

from __future__ import annotations

import math
from typing import Iterable, Mapping, Sequence

import numpy as np

# table column -> metric key (run_metrics output)
BREAKDOWN: dict[str, str] = {
    "NC": "no_ego_at_fault_collisions",
    "DAC": "drivable_area_compliance",
    "DDC": "driving_direction_compliance",
    "MP": "ego_is_making_progress",
    "EP": "ego_progress_along_expert_route",
    "TTC": "time_to_collision_within_bound",
    "SLC": "speed_limit_compliance",
    "C": "ego_is_comfortable",
}
COLUMNS = ("n", "failed", "CLS") + tuple(BREAKDOWN)


def _ok(row: Mapping) -> bool:
    s = row.get("score")
    return (not row.get("error")) and s is not None and isinstance(s, (int, float)) and math.isfinite(s)


def aggregate(rows: Iterable[Mapping], by: Sequence[str] = ("split",),
              scale: float = 100.0) -> dict[tuple, dict[str, float]]:
    """Group rows and average their scores.

    Args:
        rows: scenario rows (see module docstring).
        by: grouping keys; a row missing a key is grouped under ``""`` for it.
        scale: multiplier of every mean (100: papers report 100 x CLS).
    Returns:
        {group tuple: {"n": successful rows, "failed": failed rows, "CLS": scale x mean score,
        "NC", "DAC", "DDC", "MP", "EP", "TTC", "SLC", "C": scale x mean of each metric}},
        sorted by group. A group with no successful row has NaN means. The CLS mean is the
        plain mean over scenarios, which equals nuPlan's count-weighted mean of type means.
    """
    groups: dict[tuple, list[Mapping]] = {}
    for r in rows:
        if isinstance(r.get("metrics"), Mapping):  # benchmark-store rows nest the metrics
            r = {**r["metrics"], **{k: v for k, v in r.items() if k != "metrics"}}
        groups.setdefault(tuple(str(r.get(k, "")) for k in by), []).append(r)
    out: dict[tuple, dict[str, float]] = {}
    for key in sorted(groups):
        good = [r for r in groups[key] if _ok(r)]
        entry: dict[str, float] = {"n": float(len(good)), "failed": float(len(groups[key]) - len(good))}
        entry["CLS"] = scale * float(np.mean([r["score"] for r in good])) if good else math.nan
        for col, metric in BREAKDOWN.items():
            vals = [float(r[metric]) for r in good if metric in r]
            entry[col] = scale * float(np.mean(vals)) if vals else math.nan
        out[key] = entry
    return out


def to_markdown(table: Mapping[tuple, Mapping[str, float]], by: Sequence[str] = ("split",),
                columns: Sequence[str] = COLUMNS, digits: int = 2) -> str:
    """Markdown table of :func:`aggregate` output, one line per group."""
    head = list(by) + list(columns)
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for key, entry in table.items():
        cells = list(key)
        for c in columns:
            v = entry.get(c, math.nan)
            cells.append(str(int(v)) if c in ("n", "failed") and math.isfinite(v)
                         else ("-" if not math.isfinite(v) else f"{v:.{digits}f}"))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def to_csv_rows(table: Mapping[tuple, Mapping[str, float]], by: Sequence[str] = ("split",)) -> list[dict]:
    """Flat dicts (group keys + columns) for ``csv.DictWriter``."""
    return [{**dict(zip(by, key)), **dict(entry)} for key, entry in table.items()]

"""nuPlan closed-loop metrics (CLS) of a simulated rollout.

    Rollout --run_metrics--> {metric: value, "score"} --aggregate--> table by split / planner

Spec: ``/work/shared/docs/NUPLAN_METRICS.md``; deviations in ``docs/METRICS.md``.
"""

from diffusearch.metrics.aggregate import BREAKDOWN, aggregate, to_csv_rows, to_markdown
from diffusearch.metrics.map_predicates import ego_in_lane, in_lane, lane_index, route_objs
from diffusearch.metrics.nuplan import (
    METRIC_NAMES,
    MULTIPLIERS,
    WEIGHTS,
    MetricsConfig,
    MetricsReport,
    evaluate,
    metric_details,
    run_metrics,
    scenario_score,
)

__all__ = [
    "BREAKDOWN", "METRIC_NAMES", "MULTIPLIERS", "WEIGHTS",
    "MetricsConfig", "MetricsReport",
    "aggregate", "ego_in_lane", "evaluate", "in_lane", "lane_index", "metric_details", "route_objs",
    "run_metrics", "scenario_score", "to_csv_rows", "to_markdown",
]

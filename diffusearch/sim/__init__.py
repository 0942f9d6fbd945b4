"""Closed-loop simulation (nuPlan protocol) and the benchmark runner.

``simulate(scene, planner, agents="log"|"idm", duration_s=15.0, seed=0) -> Rollout``;
``save_rollout(rollout, path)`` / ``load_rollout(path)`` (npz + json);
``diffusearch.sim.planners.make_planner(name)`` builds a benchmark row's planner.
"""

from diffusearch.sim.rollout_io import load_rollout, save_rollout
from diffusearch.sim.simulator import ScenarioTooShort, rollout_scene, simulate

__all__ = ["simulate", "save_rollout", "load_rollout", "ScenarioTooShort", "rollout_scene"]

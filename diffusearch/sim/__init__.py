"""Closed-loop simulation (nuPlan protocol): the simulator, its agents and rollout files.

``simulate(scene, planner, agents="log"|"idm", duration_s=15.0, seed=0) -> Rollout``;
``save_rollout(rollout, path)`` / ``load_rollout(path)`` (npz + json). The benchmark that runs
planner rows (:mod:`diffusearch.rows`) over many scenes is :mod:`diffusearch.experiments`.
"""

from diffusearch.sim.rollout_io import load_rollout, save_rollout
from diffusearch.sim.simulator import ScenarioTooShort, rollout_scene, simulate

__all__ = ["simulate", "save_rollout", "load_rollout", "ScenarioTooShort", "rollout_scene"]

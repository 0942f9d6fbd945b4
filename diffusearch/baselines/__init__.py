"""Baseline planners for the closed-loop benchmark: expert log replay, IDM lane following,
PDM-Closed-style proposal scoring."""

from diffusearch.baselines.expert import ExpertPlanner
from diffusearch.baselines.idm_planner import IDMPlanner
from diffusearch.baselines.pdm_closed import PDMClosedPlanner

__all__ = ["ExpertPlanner", "IDMPlanner", "PDMClosedPlanner"]

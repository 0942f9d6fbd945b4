"""diffusearch: hybrid trajectory planning after DiffuSearch (guided joint diffusion + MCTS).

One set of driving objectives, compiled three ways, guides every stage::

                   objectives.ObjectiveSet ─────────┬──────────────────────────────┐
                                             guidance_loss                mcts_reward | casadi_cost
                                                    ▼                              ▼
  Scene ─scene.features→ tensors ─model.propose→ Prediction ─refiner.refine→ Refinement → Plan
    ▲                                                                                     │
    └──────────────────────── sim.simulate (tracker + bicycle, log / IDM agents) ←────────┘
  Rollout ─metrics.run_metrics→ {metric: value} ─metrics.aggregate→ CLS tables

Public entry points (imported lazily so that ``import diffusearch`` stays cheap):
``Planner`` (its options: ``PlannerConfig``), ``ObjectiveSet``, ``objective``, ``get_refiner``,
``DiffusionModel``, ``simulate``, ``run_metrics``, ``synthetic_suite``, ``load_scenes`` and the
data types in :mod:`diffusearch.types`.
"""

from __future__ import annotations

import importlib

from diffusearch.types import (Budget, Lane, Map, Plan, PlanningContext, Prediction, Recording,
                               Refinement, RefineStatus, Rollout, Scene, StateIdx, Tracks,
                               VehicleParams)

__version__ = "0.1.0"

_LAZY = {
    "Planner": ("diffusearch.planner", "Planner"),
    "PlannerConfig": ("diffusearch.planner", "PlannerConfig"),
    "ObjectiveSet": ("diffusearch.objectives", "ObjectiveSet"),
    "objective": ("diffusearch.objectives", "objective"),
    "get_refiner": ("diffusearch.refiners", "get_refiner"),
    "DiffusionModel": ("diffusearch.model", "DiffusionModel"),
    "simulate": ("diffusearch.sim", "simulate"),
    "run_metrics": ("diffusearch.metrics", "run_metrics"),
    "synthetic_suite": ("diffusearch.synthetic", "suite"),
    "make_scenario": ("diffusearch.synthetic", "make_scenario"),
    "load_scenes": ("diffusearch.data", "load_scenes"),
    "solve": ("diffusearch.commonroad_io.solver", "solve"),
}

__all__ = ["Budget", "Lane", "Map", "Plan", "PlanningContext", "Prediction", "Recording",
           "Refinement", "RefineStatus", "Rollout", "Scene", "StateIdx", "Tracks", "VehicleParams",
           *_LAZY]


def __getattr__(name: str):
    if name in _LAZY:
        module, attr = _LAZY[name]
        return getattr(importlib.import_module(module), attr)
    raise AttributeError(f"module 'diffusearch' has no attribute {name!r}")

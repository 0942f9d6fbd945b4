"""The identity refiner: returns the proposal unchanged (the "no refinement" ablation)."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from diffusearch import objectives as obj
from diffusearch.dynamics import actions_from_trajectory
from diffusearch.objectives import ObjectiveSet
from diffusearch.refiners.base import make_config
from diffusearch.types import Budget, PlanningContext, Prediction, Refinement, RefineStatus


@dataclass(frozen=True, slots=True)
class NoneConfig:
    """Options of :class:`NoneRefiner`.

    Attributes:
        score: evaluate ``mcts_reward``/``breakdown`` of the proposal for the diagnostics.
    """

    score: bool = True

    def validate(self) -> None:
        """Nothing to check (one boolean option)."""


class NoneRefiner:
    """Returns ``prediction.ego`` as the plan (actions by inverting the bicycle model)."""

    Config = NoneConfig

    def __init__(self, config: NoneConfig | None = None, **overrides):
        self.config = make_config(NoneConfig, config, overrides, "NoneRefiner")

    def refine(self, prediction: Prediction, context: PlanningContext,
               objectives: ObjectiveSet | None, budget: Budget) -> Refinement:
        """Return the proposal (status ``SKIPPED``); its ``reward`` and ``breakdown`` when
        ``config.score`` (else NaN and empty). No ``extras``."""
        t0 = time.perf_counter()
        ego = np.asarray(prediction.ego, np.float64)
        actions = actions_from_trajectory(context.ego_state0[None], ego[None], context.vehicle,
                                          context.dt_s)[0]
        reward, parts = float("nan"), {}
        if self.config.score and objectives is not None:
            reward = float(obj.mcts_reward(objectives, context)(ego[None])[0])
            parts = {k: float(v[0]) for k, v in
                     obj.breakdown(objectives, context, ego[None]).items()}
        return Refinement(trajectory=ego.copy(), actions=actions, reward=reward, breakdown=parts,
                          time_s=time.perf_counter() - t0, status=RefineStatus.SKIPPED)

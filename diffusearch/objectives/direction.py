"""Driving-direction objective (not one of the paper's four; opt-in by name).

With u(x) the lanes' driving direction at the ego centre (``PlanningContext.lane_direction``:
the mean unit direction of the covering lanes, zero off the lanes and where they disagree),
h_tau the ego's heading and v_tau its speed::

    O = mean_tau max(-v_tau (u(x_tau) . h_tau), 0)      [m/s]   (speed_weighted, the default)
    O = mean_tau max(-(u(x_tau) . h_tau), 0)            [-]     (speed_weighted=False)

the ego's mean speed against the lane it is in, or the share of the horizon it spends headed
against it. Zero while the ego drives with its lane, across it, in an intersection or off the
lanes, so it is sparse like the paper's terms; it is what the closed-loop score's
driving-direction multiplier (backward progress along the lane) measures and what a plan that
cuts through the oncoming lanes of a turn lacks. The speed-weighted form can be escaped by
stopping; the heading form only by leaving the oncoming lane. Torch only: the CasADi refiner
does not take it (no smooth form of the lane grid yet).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from diffusearch.objectives._ops import vector_lookup_torch
from diffusearch.objectives.registry import ObjectiveParams, objective


@dataclass(frozen=True)
class DrivingDirectionParams(ObjectiveParams):
    """Args: speed_weighted: weigh each step by the ego's speed (cost in m/s) or not
    (the share of the horizon headed against the lane)."""

    speed_weighted: bool = True


def _along(ego, tctx):
    """``u . h`` ``[B, T]``: the heading's component along the lane direction at the centre."""
    u = vector_lookup_torch(tctx.lane_dir_quad.to(ego.dtype), tctx.lane_dir_shape,
                            tctx.lane_dir_origin.to(ego.dtype),
                            tctx.lane_dir_inv_res.to(ego.dtype), ego[..., :2])  # [B, T, 2]
    return u[..., 0] * torch.cos(ego[..., 2]) + u[..., 1] * torch.sin(ego[..., 2])


def against_lane(ego, tctx):
    """``max(-(u . h), 0)`` ``[B, T]``: 1 headed straight against the lane, 0 with or across it,
    off the lanes and where the lanes disagree."""
    return (-_along(ego, tctx)).clamp_min(0.0)


def against_lane_speed(ego, tctx):
    """Speed ``[B, T]`` [m/s] with which the ego drives against its lane's direction (>= 0)."""
    return (-ego[..., 3] * _along(ego, tctx)).clamp_min(0.0)


@objective("driving_direction", weight=20.0, params=DrivingDirectionParams)
def driving_direction(ego, tctx, p: DrivingDirectionParams):
    """Mean speed against the lane direction (or share of steps headed against it) -> [B] >= 0."""
    step = against_lane_speed(ego, tctx) if p.speed_weighted else against_lane(ego, tctx)
    return step.mean(-1)

"""Driving-direction objective (not one of the paper's four; opt-in by name).

With u(x) the lanes' driving direction at the ego centre (``PlanningContext.lane_direction``:
the mean unit direction of the covering lanes, zero off the lanes and where they disagree),
h_tau the ego's heading and v_tau its speed::

    O = mean_tau max(-v_tau (u(x_tau) . h_tau), 0)      [m/s]

the ego's mean speed against the lane it is in. Zero while the ego drives with its lane, across
it, in an intersection or off the lanes, so it is sparse like the paper's terms; it is what the
closed-loop score's driving-direction multiplier (backward progress along the lane) measures
and what a plan that cuts through the oncoming lanes of a turn lacks. Torch only: the CasADi
refiner does not take it (no smooth form of the lane grid yet).
"""

from __future__ import annotations

import torch

from diffusearch.objectives._ops import vector_lookup_torch
from diffusearch.objectives.registry import ObjectiveParams, objective


def against_lane_speed(ego, tctx):
    """Speed ``[B, T]`` [m/s] with which the ego drives against its lane's direction (>= 0)."""
    u = vector_lookup_torch(tctx.lane_dir_quad.to(ego.dtype), tctx.lane_dir_shape,
                            tctx.lane_dir_origin.to(ego.dtype),
                            tctx.lane_dir_inv_res.to(ego.dtype), ego[..., :2])  # [B, T, 2]
    along = u[..., 0] * torch.cos(ego[..., 2]) + u[..., 1] * torch.sin(ego[..., 2])
    return (-ego[..., 3] * along).clamp_min(0.0)


@objective("driving_direction", weight=20.0, params=ObjectiveParams)
def driving_direction(ego, tctx, p: ObjectiveParams):
    """Mean speed against the lane direction -> [B] >= 0, in m/s."""
    return against_lane_speed(ego, tctx).mean(-1)

"""Objective guidance on the x0 prediction (paper eq:guidance / eq:objective_function).

At each denoising step inside a window of diffusion time, the ego rows of the predicted clean
trajectory are moved along ``-grad O(x0)`` where ``O = objectives.guidance_loss(objs, ctx)`` is
evaluated on the ego trajectory with the model's OWN agent estimate as obstacles. The step is
preconditioned to metres (``w`` metres per unit gradient) and clipped per point.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch

from diffusearch.types import DT_S

CostFn = Callable[..., torch.Tensor]  # (ego [B, T, 4], agent_boxes [B, M, T, 5]) -> [B]


@dataclass(frozen=True)
class GuidanceConfig:
    """Guidance strength and window.

    Attributes:
        weight: w, step size [m per unit of cost gradient w.r.t. ego position].
        t_min, t_max: diffusion-time window (t in [0, 1], 1 = pure noise) where guidance applies.
        iterations: gradient steps per denoising step.
        max_step_m: clip of the per-point displacement of one gradient step [m].
    """

    weight: float = 4.0
    t_min: float = 0.0
    t_max: float = 0.8
    iterations: int = 2
    max_step_m: float = 1.0

    def __post_init__(self):
        if self.weight < 0 or self.iterations < 0 or self.max_step_m <= 0:
            raise ValueError("GuidanceConfig: weight, iterations >= 0 and max_step_m > 0 required")
        if not 0.0 <= self.t_min <= self.t_max <= 1.0:
            raise ValueError("GuidanceConfig: need 0 <= t_min <= t_max <= 1")

    def active(self, t: float) -> bool:
        return self.weight > 0 and self.iterations > 0 and self.t_min <= t <= self.t_max


def local_to_map_states(local: torch.Tensor, origin: torch.Tensor,
                        dt_s: float = DT_S) -> torch.Tensor:
    """Ego-frame (x, y, cos, sin) ``[B, K, T1, 4]`` (step 0 = current) -> map-frame states
    (x, y, heading, speed) ``[B, K, T1 - 1, 4]`` of steps 1..T (differentiable).

    Speed is the displacement projected on the heading over ``dt_s`` (signed).
    origin: [B, 3] (x, y, heading) of the ego frame.
    """
    c = torch.cos(origin[:, 2])[:, None, None]
    s = torch.sin(origin[:, 2])[:, None, None]
    x = origin[:, 0, None, None] + c * local[..., 0] - s * local[..., 1]
    y = origin[:, 1, None, None] + s * local[..., 0] + c * local[..., 1]
    h_loc = torch.atan2(local[..., 3], local[..., 2] + 1e-9)
    h = torch.atan2(torch.sin(h_loc + origin[:, 2, None, None]),
                    torch.cos(h_loc + origin[:, 2, None, None]))
    dx, dy = x[..., 1:] - x[..., :-1], y[..., 1:] - y[..., :-1]
    v = (dx * torch.cos(h[..., 1:]) + dy * torch.sin(h[..., 1:])) / dt_s
    return torch.stack([x[..., 1:], y[..., 1:], h[..., 1:], v], -1)


def guide_x0(x0n: torch.Tensor, denorm: Callable[[torch.Tensor], torch.Tensor],
             origin: torch.Tensor, agent_size: torch.Tensor, cost: CostFn,
             cfg: GuidanceConfig, target_std: torch.Tensor) -> torch.Tensor:
    """Guided x0: ``cfg.iterations`` preconditioned gradient steps on the ego row.

    Args:
        x0n: [B, K, T1, 4] normalised x0 prediction (row 0 = ego).
        denorm: normalised ``[B, K, T1, 4]`` -> ego-frame (x, y, cos, sin), same shape.
        origin: [B, 3] ego frame in the map frame.
        agent_size: [B, K - 1, 2] (length, width) of the predicted neighbours [m].
        cost: objective cost ``(ego [B, T, 4], agent_boxes [B, K-1, T, 5]) -> [B]``.
        cfg: guidance configuration.
        target_std: [4] normalisation scale (to express the step in metres).
    Returns:
        [B, K, T1, 4] x0 with the ego row moved (neighbours untouched, detached).
    """
    x0n = x0n.detach()
    with torch.no_grad():
        agents = local_to_map_states(denorm(x0n)[:, 1:], origin)  # [B, M, T, 4]
        t = agents.shape[2]
        boxes = torch.cat([agents[..., :3], agent_size[:, :, None, :].expand(-1, -1, t, 2)], -1)
    ego_n = x0n[:, :1].clone()
    precond = 1.0 / target_std**2  # metres-step -> normalised-step
    for _ in range(cfg.iterations):
        with torch.enable_grad():
            e = ego_n.detach().requires_grad_(True)
            ego = local_to_map_states(denorm(torch.cat([e, x0n[:, 1:]], 1))[:, :1], origin)[:, 0]
            loss = cost(ego, boxes).sum()
            (g,) = torch.autograd.grad(loss, e)
        g = torch.nan_to_num(g, nan=0.0, posinf=0.0, neginf=0.0)
        g[:, :, 0] = 0.0  # the current state is pinned
        g[..., 2:] = 0.0  # move positions only (headings stay the model's)
        delta = -cfg.weight * g * precond  # normalised units
        step_m = delta[..., :2] * target_std[:2]
        norm = step_m.norm(dim=-1, keepdim=True)
        delta = delta * torch.clamp(cfg.max_step_m / (norm + 1e-9), max=1.0)
        ego_n = ego_n + delta
    return torch.cat([ego_n, x0n[:, 1:]], 1).detach()

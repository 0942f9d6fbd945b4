"""Objective guidance on the x0 prediction (paper eq:guidance / eq:objective_function).

At each denoising step inside a window of diffusion time, the ego rows of the predicted clean
trajectory are moved along ``-grad O(x0)`` where ``O = objectives.guidance_loss(objs, ctx)`` is
evaluated on the ego trajectory with the model's OWN agent estimate as obstacles. The step is
expressed in metres (its largest per-point displacement is ``w * max_step_m``) and a batched
line search over a few fractions of it keeps the best, so the very different gradient scales
of the exponential collision/drivable terms and the jerk term cannot make a step overshoot.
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
        weight: w, scales the largest per-point displacement of one step (w * max_step_m).
        t_min, t_max: diffusion-time window (t in [0, 1], 1 = pure noise) where guidance applies.
        iterations: gradient steps per denoising step.
        max_step_m: largest per-point displacement of one full gradient step [m] (the line
            search tries fractions of it).
        step_rule: length of the full step: "peak" scales the descent direction so its largest
            per-point displacement is ``weight * max_step_m``; "polyak" takes the step
            ``O / |grad O|^2`` that would bring the cost (>= 0, ideal 0) to 0 to first order,
            capped at that displacement (no cost, no move; a small cost, a small move).
        accel_cap_mps2: if set, the displacement of the point ``k`` steps ahead is capped at
            ``accel_cap_mps2 * (k dt)^2 / 2``, the offset a constant acceleration of that size
            reaches in that time (guidance cannot jump the near future sideways).
    """

    weight: float = 1.0
    t_min: float = 0.0
    t_max: float = 0.5
    iterations: int = 1
    max_step_m: float = 5.0
    step_rule: str = "peak"
    accel_cap_mps2: float | None = None

    def __post_init__(self):
        if self.weight < 0 or self.iterations < 0 or self.max_step_m <= 0:
            raise ValueError("GuidanceConfig: weight, iterations >= 0 and max_step_m > 0 required")
        if not 0.0 <= self.t_min <= self.t_max <= 1.0:
            raise ValueError("GuidanceConfig: need 0 <= t_min <= t_max <= 1")
        if self.step_rule not in ("peak", "polyak"):
            raise ValueError(f"GuidanceConfig.step_rule must be 'peak' or 'polyak', "
                             f"got {self.step_rule!r}")
        if self.accel_cap_mps2 is not None and not self.accel_cap_mps2 > 0:
            raise ValueError(f"GuidanceConfig.accel_cap_mps2 must be > 0 or None, "
                             f"got {self.accel_cap_mps2}")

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
             cfg: GuidanceConfig, target_std: torch.Tensor,
             smooth: torch.Tensor | None = None) -> torch.Tensor:
    """Guided x0: ``cfg.iterations`` gradient steps on the ego row with a batched line search.

    Each iteration takes ``g = grad O(ego)`` (eq:guidance; O is the weighted objective sum on the
    ego trajectory with the model's own neighbour estimate as obstacles), scales the descent
    direction so its largest per-point displacement is ``cfg.weight * cfg.max_step_m`` metres,
    evaluates O at ``LINE_SEARCH`` fractions of that step in one batched call, and keeps the best
    (possibly no move). So a guidance step never raises O of the x0 it is applied to, whatever
    the scale of the objectives' gradients.

    Args:
        x0n: [B, K, T1, 4] normalised x0 prediction (row 0 = ego).
        denorm: normalised ``[B, K, T1, 4]`` -> ego-frame (x, y, cos, sin), same shape; affine
            with scale ``target_std`` (``x * target_std + denorm(0)``).
        origin: [B, 3] ego frame in the map frame.
        agent_size: [B, K - 1, 2] (length, width) of the predicted neighbours [m].
        cost: objective cost ``(ego [B, T, 4], agent_boxes [B, K-1, T, 5]) -> [B]``.
        cfg: guidance configuration.
        target_std: [4] normalisation scale (to express the step in metres).
        smooth: optional ``[T1, T1]`` projection applied to the step along time (keeps the
            guided trajectory as smooth as the sampler's x0).
    Returns:
        [B, K, T1, 4] x0 with the ego row moved (neighbours untouched, detached).
    """
    x0n = x0n.detach()
    b = x0n.shape[0]
    rest = x0n[:, 1:]
    with torch.no_grad():
        agents = local_to_map_states(denorm(x0n)[:, 1:], origin)  # [B, M, T, 4]
        t = agents.shape[2]
        boxes = torch.cat([agents[..., :3], agent_size[:, :, None, :].expand(-1, -1, t, 2)], -1)
    fr = torch.tensor(LINE_SEARCH, dtype=x0n.dtype)  # [S]
    n_s = len(LINE_SEARCH)
    base = denorm(torch.zeros_like(x0n))[:, :1]  # denorm is affine: x * std + base

    def ego_states(e: torch.Tensor, rep: int = 1) -> torch.Tensor:
        """[rep * B, 1, T1, 4] normalised ego rows (tiled batch-major) -> [rep * B, T, 4] map."""
        loc = e * target_std + base.repeat(rep, 1, 1, 1)
        return local_to_map_states(loc, origin.repeat(rep, 1))[:, 0]

    ego_n = x0n[:, :1].clone()
    for _ in range(cfg.iterations):
        with torch.enable_grad():
            e = ego_n.detach().requires_grad_(True)
            c0 = cost(ego_states(e), boxes)
            (g,) = torch.autograd.grad(c0.sum(), e)
        g = torch.nan_to_num(g, nan=0.0, posinf=0.0, neginf=0.0)
        g[:, :, 0] = 0.0  # the current state is pinned
        g[..., 2:] = 0.0  # move positions only (headings stay the model's)
        g_m = g[..., :2] / target_std[:2]  # gradient w.r.t. positions in metres
        if smooth is not None:
            g_m = smooth @ g_m
        peak = g_m.norm(dim=-1).amax(dim=(1, 2))  # [B]
        if not bool((peak > 0).any()):  # no objective active: every step would be 0 (sparse)
            break
        peak = peak.clamp(min=1e-12)
        length = torch.full_like(peak, cfg.weight * cfg.max_step_m)  # largest displacement [m]
        if cfg.step_rule == "polyak":  # O / |g|^2 along -g, in metres
            g2 = g_m.square().sum(dim=(1, 2, 3)).clamp(min=1e-24)
            length = torch.minimum(length, c0.detach().to(g_m.dtype) / g2 * peak)
        d_m = -g_m / peak[:, None, None, None] * length[:, None, None, None]  # metres
        if cfg.accel_cap_mps2 is not None:
            k = torch.arange(d_m.shape[2], dtype=d_m.dtype)
            cap = 0.5 * cfg.accel_cap_mps2 * (k * DT_S) ** 2  # [T1]
            norm = d_m.norm(dim=-1, keepdim=True).clamp(min=1e-12)
            d_m = d_m * torch.clamp(cap[:, None] / norm, max=1.0)
        d_n = torch.zeros_like(g)
        d_n[..., :2] = d_m / target_std[:2]
        # batched line search over the step fractions (candidates [S * B], step-major)
        cand = ego_n[None] + fr[:, None, None, None, None] * d_n[None]  # [S, B, 1, T1, 4]
        cand = cand.reshape(n_s * b, *ego_n.shape[1:])
        with torch.no_grad():
            cs = cost(ego_states(cand, n_s), boxes.repeat(n_s, 1, 1, 1)).view(n_s, b)
        cs = torch.cat([c0.detach()[None], cs], 0)  # fraction 0 = stay
        best = cs.argmin(0)  # [B]
        step = torch.cat([torch.zeros(1), fr])[best]
        ego_n = ego_n + step[:, None, None, None] * d_n
    return torch.cat([ego_n, rest], 1).detach()


LINE_SEARCH = (1.0, 0.5, 0.25, 0.1, 0.03)  # fractions of the full guidance step tried

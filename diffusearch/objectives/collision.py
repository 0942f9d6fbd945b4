"""Collision objective (paper eq:guidance_collision).

For every valid agent M and step tau, D = exact signed distance between the ego box and the
agent box (:func:`diffusearch.geometry.box_signed_distance_torch`: Euclidean gap when separated,
minus the SAT penetration depth when overlapping). With u = max(1 - D / r, 0)::

    O = sum_{0<D<r} Psi'(g u) / (#{0<D<r} + eps)  +  sum_{D<=0} Psi'(g u) / (#{D<=0} + eps)

Deviations from the paper's literal equation, for a cost that is >= 0 and exactly 0 when no agent
is within the sensitivity radius:

* Psi'(x) = Psi(x) - 1 = e^x - x - 1 (the paper's Psi(0) = 1 would make an ideal trajectory
  cost 2);
* the first normaliser counts only pairs inside the radius (0 < D < r) rather than every pair
  with D > 0, so far-away agents do not dilute the penalty; touching (D = 0) counts as overlap;
* ``g`` (``CollisionParams.gain``) is the paper's w_collision *inside* Psi; the outer weight of
  the term is the ObjectiveSet weight, like every other term.
"""

from __future__ import annotations

from dataclasses import dataclass

from diffusearch.objectives._ops import FAR_M, psi1_casadi, psi1_torch
from diffusearch.objectives.registry import ObjectiveParams, objective


@dataclass(frozen=True)
class CollisionParams(ObjectiveParams):
    """Args: radius_m: sensitivity radius r [m]; gain: g inside Psi [-];
    eps: zero-division guard; casadi_sharpness_per_m: smooth-min sharpness k of the CasADi
    disc approximation [1/m]; casadi_count_sharpness_per_m: sigmoid slope of its soft counts."""

    radius_m: float = 1.5
    gain: float = 2.0
    eps: float = 1e-6
    casadi_sharpness_per_m: float = 20.0
    casadi_count_sharpness_per_m: float = 20.0

    def validate(self) -> None:
        super().validate()
        if self.radius_m <= 0 or self.gain <= 0 or self.eps <= 0:
            raise ValueError("CollisionParams: radius_m, gain and eps must be > 0")


def signed_distances(ego, tctx):
    """Ego-vs-agent signed distance ``[B, M, T]`` [m] and validity ``[B|1, M, T]`` (torch)."""
    import torch

    from diffusearch.geometry import box_signed_distance_torch

    b, t = ego.shape[0], ego.shape[1]
    size = tctx.ego_size.to(ego.dtype).expand(b, t, 2)
    ego_boxes = torch.cat([ego[..., :3], size], dim=-1)[:, None]  # [B, 1, T, 5]
    agents = tctx.agent_boxes[..., :t, :].to(ego.dtype)  # [M, T, 5] or [B, M, T, 5]
    valid = tctx.agent_valid[..., :t]
    if agents.shape[-2] < t:
        raise ValueError(f"objective 'collision': agent boxes cover {agents.shape[-2]} steps, "
                         f"the ego trajectory {t}")
    far = torch.tensor([FAR_M, FAR_M, 0.0, 1.0, 1.0], dtype=ego.dtype, device=ego.device)
    agents = torch.where(valid[..., None], agents, far)
    if agents.dim() == 3:
        agents, valid = agents[None], valid[None]
    return box_signed_distance_torch(ego_boxes, agents), valid


@objective("collision", weight=100.0, params=CollisionParams, casadi_rtol=1.0)
def collision(ego, tctx, p: CollisionParams):
    """Proximity/overlap penalty against valid agents (eq:guidance_collision) -> [B] >= 0."""
    d, valid = signed_distances(ego, tctx)  # [B, M, T]
    phi = psi1_torch(p.gain * (1.0 - d / p.radius_m).clamp_min(0.0))
    near = valid & (d > 0) & (d < p.radius_m)
    hit = valid & (d <= 0)
    zero = phi.new_zeros(())
    near_cost = phi.where(near, zero).sum((-1, -2)) / (near.sum((-1, -2)) + p.eps)
    hit_cost = phi.where(hit, zero).sum((-1, -2)) / (hit.sum((-1, -2)) + p.eps)
    return near_cost + hit_cost


# ----------------------------------------------------------------------------- CasADi twin
def disc_cover(length, width, n: int = 3):
    """Offsets [n] along the heading and radius of n discs covering a box (numpy or MX)."""
    offs = [(-0.5 + (i + 0.5) / n) * length for i in range(n)]
    radius = ((length / (2 * n)) ** 2 + (width / 2) ** 2) ** 0.5
    return offs, radius


def casadi_signed_distances(ego, cctx, k: float):
    """Smooth conservative ego-agent distance ``[T, M]`` MX from 3 + 3 covering discs.

    Bound (separated boxes): ``D - delta_ego - delta_agent - ln(9) / k <= D_casadi <= D`` with
    ``delta = rho - min(L / 6, W / 2)``, ``rho = sqrt((L / 6)^2 + (W / 2)^2)``; overlapping boxes
    always give ``D_casadi < 0``.
    """
    import casadi as ca

    t, m = cctx.horizon, cctx.max_agents
    ones_m = ca.DM.ones(1, m)
    eo, er = disc_cover(cctx.ego_size[0], cctx.ego_size[1])
    ao, ar = disc_cover(cctx.agent_len, cctx.agent_wid)  # MX [T, M] each
    ac, as_ = ca.cos(cctx.agent_h), ca.sin(cctx.agent_h)
    ec, es = ca.cos(ego[:, 2]), ca.sin(ego[:, 2])
    terms = []
    for oe in eo:
        ex = ca.mtimes(ego[:, 0] + oe * ec, ones_m)  # [T, M]
        ey = ca.mtimes(ego[:, 1] + oe * es, ones_m)
        for oa in ao:
            dx = ex - (cctx.agent_x + oa * ac)
            dy = ey - (cctx.agent_y + oa * as_)
            terms.append(ca.sqrt(dx * dx + dy * dy + 1e-9) - er - ar)
    mn = terms[0]
    for tt in terms[1:]:
        mn = ca.fmin(mn, tt)
    acc = 0
    for tt in terms:
        acc = acc + ca.exp(-k * (tt - mn))
    del t
    return mn - ca.log(acc) / k


@collision.casadi
def _collision_casadi(ego, cctx, p: CollisionParams):
    """Smooth twin: disc distances, sigmoid soft counts (same normalisation as the torch term)."""
    import casadi as ca

    d = casadi_signed_distances(ego, cctx, p.casadi_sharpness_per_m)  # [T, M]
    valid = cctx.agent_valid
    phi = psi1_casadi(p.gain * ca.fmax(1.0 - d / p.radius_m, 0.0))
    ks = p.casadi_count_sharpness_per_m
    w_near = valid * _sigmoid(ks * d) * _sigmoid(ks * (p.radius_m - d))
    w_hit = valid * _sigmoid(-ks * d)
    return (ca.sum1(ca.sum2(w_near * phi)) / (ca.sum1(ca.sum2(w_near)) + p.eps)
            + ca.sum1(ca.sum2(w_hit * phi)) / (ca.sum1(ca.sum2(w_hit)) + p.eps))


def _sigmoid(x):
    import casadi as ca

    return 0.5 * (1.0 + ca.tanh(0.5 * x))

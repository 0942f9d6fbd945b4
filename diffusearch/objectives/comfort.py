"""Comfort objective (paper eq:guidance_comfort).

Jerk is the third finite difference of the positions, starting at the current position
(``ctx.ego_state0``), split into longitudinal / lateral parts along the heading::

    j_k = (p_{k+3} - 3 p_{k+2} + 3 p_{k+1} - p_k) / dt^3,   k = 0 .. T-3 (p_0 = current)
    O = mean_k [ 1/2 max(|j_lon,k| - j_lon_max, 0)^2 + 1/2 max(|j_lat,k| - j_lat_max, 0)^2 ]

Deviation: the paper writes ``|j_max - j|``, which would penalise jerk *below* the threshold; we
read it as the exceedance ``|j| - j_max`` ("beyond thresholds", as its text says); the
``Delta tau^3`` factor is absorbed by computing jerk in m/s^3. w_comfort is the ObjectiveSet
weight. Positions (not the speed column) are used, so guidance gradients reach the positions.
"""

from __future__ import annotations

from dataclasses import dataclass

from diffusearch.objectives.registry import ObjectiveParams, objective


@dataclass(frozen=True)
class ComfortParams(ObjectiveParams):
    """Args: j_lon_max_mps3, j_lat_max_mps3: jerk thresholds [m/s^3] (nuPlan's lon bound 4.13)."""

    j_lon_max_mps3: float = 4.13
    j_lat_max_mps3: float = 4.13

    def validate(self) -> None:
        super().validate()
        if self.j_lon_max_mps3 < 0 or self.j_lat_max_mps3 < 0:
            raise ValueError("ComfortParams: thresholds must be >= 0")


def jerk_lon_lat(ego, tctx):
    """Longitudinal and lateral jerk ``[B, T-2]`` each [m/s^3] (torch)."""
    import torch

    b = ego.shape[0]
    s0 = tctx.ego_state0.to(ego.dtype)
    xy = torch.cat([s0[:2].expand(b, 1, 2), ego[..., :2]], 1)  # [B, T+1, 2]
    head = torch.cat([s0[2:3].expand(b, 1), ego[..., 2]], 1)  # [B, T+1]
    j = (xy[:, 3:] - 3 * xy[:, 2:-1] + 3 * xy[:, 1:-2] - xy[:, :-3]) / tctx.dt_s**3
    h = head[:, 2:-1]
    c, s = torch.cos(h), torch.sin(h)
    return j[..., 0] * c + j[..., 1] * s, -j[..., 0] * s + j[..., 1] * c


@objective("comfort", weight=0.1, params=ComfortParams)
def comfort(ego, tctx, p: ComfortParams):
    """Jerk beyond the thresholds (eq:guidance_comfort) -> [B] >= 0, in (m/s^3)^2."""
    jl, jt = jerk_lon_lat(ego, tctx)
    e_lon = (jl.abs() - p.j_lon_max_mps3).clamp_min(0.0)
    e_lat = (jt.abs() - p.j_lat_max_mps3).clamp_min(0.0)
    return 0.5 * (e_lon.square() + e_lat.square()).mean(-1)


@comfort.casadi
def _comfort_casadi(ego, cctx, p: ComfortParams):
    """Exact twin (max(|x| - c, 0)^2 is C1 for c > 0)."""
    import casadi as ca

    xy = ca.vertcat(ca.horzcat(cctx.x0[0], cctx.x0[1]), ego[:, 0:2])
    head = ca.vertcat(cctx.x0[2], ego[:, 2])
    j = (xy[3:, :] - 3 * xy[2:-1, :] + 3 * xy[1:-2, :] - xy[:-3, :]) / cctx.dt_s**3
    h = head[2:-1]
    jl = j[:, 0] * ca.cos(h) + j[:, 1] * ca.sin(h)
    jt = -j[:, 0] * ca.sin(h) + j[:, 1] * ca.cos(h)
    e = (ca.fmax(ca.fabs(jl) - p.j_lon_max_mps3, 0) ** 2
         + ca.fmax(ca.fabs(jt) - p.j_lat_max_mps3, 0) ** 2)
    return 0.5 * ca.sum1(e) / (cctx.horizon - 2)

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

from diffusearch.objectives import xp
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


def jerk_lon_lat(ego, ctx):
    """Longitudinal and lateral jerk ``[B, T-2]`` each [m/s^3]."""
    xy = xp.with_current(ego[..., :2], ctx.ego_state0[:2])  # [B, T+1, 2]
    head = xp.with_current(ego[..., 2], ctx.ego_state0[2])  # [B, T+1]
    j = (xy[:, 3:] - 3 * xy[:, 2:-1] + 3 * xy[:, 1:-2] - xy[:, :-3]) / ctx.dt_s**3
    h = head[:, 2:-1]
    c, s = xp.cos(h), xp.sin(h)
    return j[..., 0] * c + j[..., 1] * s, -j[..., 0] * s + j[..., 1] * c


@objective("comfort", weight=0.1, params=ComfortParams, xp=True)
def comfort(ego, ctx, p: ComfortParams):
    """Jerk beyond the thresholds (eq:guidance_comfort) -> [B] >= 0, in (m/s^3)^2.

    One function for every backend (xp); its CasADi form is exact (max(|x| - c, 0)^2 is C1
    for c > 0)."""
    jl, jt = jerk_lon_lat(ego, ctx)
    e_lon = xp.relu(xp.abs(jl) - p.j_lon_max_mps3)
    e_lat = xp.relu(xp.abs(jt) - p.j_lat_max_mps3)
    return 0.5 * xp.mean(xp.square(e_lon) + xp.square(e_lat), -1)

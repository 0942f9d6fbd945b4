"""Route-keeping objective (not one of the paper's four; opt-in by name).

With d_tau the distance of the ego centre at step tau to the route's centre polyline
(``ctx.route_centerline``) and m the tolerated offset::

    O = mean_tau max(d_tau - m, 0)^2      [m^2]

Zero while the ego stays within ``margin_m`` of the centre line, so it is sparse like the
paper's terms; it is what PDM-Closed's centre-line proposals get for free and what a plan
learned on other roads lacks where it drifts towards an edge or between two lanes.
Written once with :mod:`diffusearch.objectives.xp`: the same function is the torch guidance
term, the MCTS reward term and (compiled) the CasADi cost.
"""

from __future__ import annotations

from dataclasses import dataclass

from diffusearch.objectives import xp
from diffusearch.objectives.registry import ObjectiveParams, objective

_EPS = 1e-12  # inside sqrt and as the zero-length-segment guard


@dataclass(frozen=True)
class RouteKeepingParams(ObjectiveParams):
    """Args: margin_m: distance from the centre line tolerated before the cost starts [m]."""

    margin_m: float = 0.5

    def validate(self) -> None:
        super().validate()
        if not 0.0 <= self.margin_m < 10.0:
            raise ValueError(f"RouteKeepingParams.margin_m must be in [0, 10) m, "
                             f"got {self.margin_m}")


def polyline_distance(xy, line):
    """Distance ``[B, T]`` of the points ``xy [B, T, 2]`` to the polyline ``line [P, 2]``
    (closest point over all segments; any xp backend)."""
    start = line[:-1]  # [P-1, 2]
    seg = line[1:] - start
    rx, ry = xy[..., 0:1] - start[:, 0], xy[..., 1:2] - start[:, 1]  # [B, T, P-1]
    along = (rx * seg[:, 0] + ry * seg[:, 1]) / xp.clip(xp.sum(seg * seg, -1), _EPS)
    t = xp.clip(along, 0.0, 1.0)
    qx, qy = rx - t * seg[:, 0], ry - t * seg[:, 1]
    return xp.sqrt(xp.amin(qx * qx + qy * qy, -1) + _EPS)


@objective("route_keeping", weight=10.0, params=RouteKeepingParams, xp=True)
def route_keeping(ego, ctx, p: RouteKeepingParams):
    """Ego centre farther than ``margin_m`` from the route centre line -> [B] >= 0, in m^2."""
    d = polyline_distance(ego[..., :2], ctx.route_centerline)
    return xp.mean(xp.square(xp.relu(d - p.margin_m)), -1)

"""Progress objective (paper eq:guidance_progress).

With the mean speed vbar = (path length from the current position over the T steps) / (T dt) and
the band [v_low, v_high] (v_high <= speed limit)::

    O = max(|vbar - v_target| - delta, 0)^2,   v_target = (v_low + v_high) / 2,
                                               delta = (v_high - v_low) / 2

The band scales with the scene's speed limit by default (``v_low_frac``, ``v_high_frac``); the
absolute ``v_low_mps`` / ``v_high_mps`` override it. The paper's w_progress is the ObjectiveSet
weight (outside the square), so the unweighted cost is in (m/s)^2.
"""

from __future__ import annotations

from dataclasses import dataclass

from diffusearch.objectives import xp
from diffusearch.objectives.registry import ObjectiveParams, objective

_EPS_M2 = 1e-12  # inside sqrt: finite gradient at standstill


@dataclass(frozen=True)
class ProgressParams(ObjectiveParams):
    """Args: v_low_frac, v_high_frac: band as fractions of the speed limit [-];
    v_low_mps, v_high_mps: absolute band edges [m/s] (override the fractions when set);
    v_high is always capped at the speed limit."""

    v_low_frac: float = 0.5
    v_high_frac: float = 1.0
    v_low_mps: float | None = None
    v_high_mps: float | None = None

    def validate(self) -> None:
        super().validate()
        if not 0 <= self.v_low_frac <= self.v_high_frac:
            raise ValueError("ProgressParams: need 0 <= v_low_frac <= v_high_frac")
        if self.v_low_mps is not None and self.v_high_mps is not None \
                and not 0 <= self.v_low_mps <= self.v_high_mps:
            raise ValueError("ProgressParams: need 0 <= v_low_mps <= v_high_mps")


def band(limit, p: ProgressParams):
    """(v_low, v_high) [m/s] for a speed limit (float, tensor, xp.Sym or CasADi MX)."""
    hi = p.v_high_frac * limit if p.v_high_mps is None else p.v_high_mps + 0.0 * limit
    hi = xp.minimum(hi, limit)
    lo = p.v_low_frac * limit if p.v_low_mps is None else p.v_low_mps + 0.0 * limit
    return xp.minimum(lo, hi), hi


def mean_speed(ego, ctx):
    """Mean speed over the horizon ``[B]`` [m/s] from the positions (current state first)."""
    xy = xp.with_current(ego[..., :2], ctx.ego_state0[:2])  # [B, T + 1, 2]
    d = xy[:, 1:] - xy[:, :-1]
    return xp.sum(xp.sqrt(xp.sum(xp.square(d), -1) + _EPS_M2), -1) / (ego.shape[1] * ctx.dt_s)


@objective("progress", weight=0.1, params=ProgressParams, xp=True)
def progress(ego, ctx, p: ProgressParams):
    """Mean speed outside the band (eq:guidance_progress) -> [B] >= 0, in (m/s)^2.

    One function for every backend (xp); its CasADi form is exact (max(x, 0)^2 is C1)."""
    lo, hi = band(ctx.speed_limit_mps, p)
    v = mean_speed(ego, ctx)
    return xp.square(xp.relu(xp.abs(v - 0.5 * (lo + hi)) - 0.5 * (hi - lo)))

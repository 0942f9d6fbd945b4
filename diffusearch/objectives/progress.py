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
    """(v_low, v_high) [m/s] for a speed limit (float, tensor or MX)."""
    hi = p.v_high_frac * limit if p.v_high_mps is None else p.v_high_mps + 0.0 * limit
    hi = _minimum(hi, limit)
    lo = p.v_low_frac * limit if p.v_low_mps is None else p.v_low_mps + 0.0 * limit
    return _minimum(lo, hi), hi


def _minimum(a, b):
    mod = type(a).__module__ + type(b).__module__
    if "casadi" in mod:
        import casadi as ca

        return ca.fmin(a, b)
    if "torch" in mod:
        import torch

        return torch.minimum(torch.as_tensor(a), torch.as_tensor(b))
    return min(a, b)


def mean_speed(ego, tctx):
    """Mean speed over the horizon ``[B]`` [m/s] from the positions (current state first)."""
    import torch

    xy = torch.cat([tctx.ego_state0[:2].to(ego.dtype).expand(ego.shape[0], 1, 2), ego[..., :2]], 1)
    d = xy.diff(dim=1)
    return (d.square().sum(-1) + _EPS_M2).sqrt().sum(-1) / (ego.shape[1] * tctx.dt_s)


@objective("progress", weight=0.1, params=ProgressParams)
def progress(ego, tctx, p: ProgressParams):
    """Mean speed outside the band (eq:guidance_progress) -> [B] >= 0, in (m/s)^2."""
    lo, hi = band(tctx.speed_limit_mps.to(ego.dtype), p)
    v = mean_speed(ego, tctx)
    return ((v - 0.5 * (lo + hi)).abs() - 0.5 * (hi - lo)).clamp_min(0.0).square()


@progress.casadi
def _progress_casadi(ego, cctx, p: ProgressParams):
    """Exact twin (max(x, 0)^2 is C1)."""
    import casadi as ca

    xy = ca.vertcat(ca.horzcat(cctx.x0[0], cctx.x0[1]), ego[:, 0:2])
    d = xy[1:, :] - xy[:-1, :]
    v = ca.sum1(ca.sqrt(ca.sum2(d * d) + _EPS_M2)) / (cctx.horizon * cctx.dt_s)
    lo, hi = band(cctx.speed_limit_mps, p)
    return ca.fmax(ca.fabs(v - 0.5 * (lo + hi)) - 0.5 * (hi - lo), 0.0) ** 2

"""Drivable-area objective (paper eq:guidance_drivable).

C_tau = max over the ego footprint (4 corners + 4 edge midpoints) of max(ESDF, 0), the ESDF being
the signed distance to the drivable-area boundary (negative inside; bilinear lookup on
``ctx.esdf``, clamped at the grid border)::

    O = sum_tau Psi'(g C_tau) / (#{C_tau > 0} + eps),    Psi'(x) = e^x - x - 1
                                                         (linear, C1, beyond x = 10)

Deviations from the paper: Psi' = Psi - 1 so that a trajectory inside the area costs exactly 0;
the footprint (not only the centre) is tested; ``g`` (``DrivableParams.gain``) is the paper's
w_drivable inside Psi, the outer weight is the ObjectiveSet weight.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import casadi as ca
import torch

from diffusearch.objectives._ops import (FOOTPRINT_UNITS, esdf_lookup_torch, psi1_casadi,
                                         psi1_torch, footprint_points_torch, smooth_max_casadi)
from diffusearch.objectives.registry import ObjectiveParams, objective


@dataclass(frozen=True)
class DrivableParams(ObjectiveParams):
    """Args: gain: g inside Psi [1/m]; eps: zero-division guard; casadi_sharpness_per_m:
    smooth-max sharpness over footprint points in the CasADi twin [1/m]; casadi_count_scale_m:
    soft count C / (C + s) of a violating step in the CasADi twin [m]."""

    gain: float = 2.0
    margin_m: float = 0.0
    eps: float = 1e-6
    casadi_sharpness_per_m: float = 50.0
    casadi_count_scale_m: float = 0.02

    def validate(self) -> None:
        super().validate()
        if self.gain <= 0 or self.eps <= 0:
            raise ValueError("DrivableParams: gain and eps must be > 0")
        if not 0.0 <= self.margin_m < 5.0:
            raise ValueError(f"DrivableParams.margin_m must be in [0, 5) m, got {self.margin_m}")


def violation(ego, tctx, margin_m: float = 0.0):
    """C_tau ``[B, T]`` [m]: worst footprint distance outside the drivable area shrunk by
    ``margin_m`` (>= 0).

    Without a gradient (the search's reward), the footprint is looked up only at the steps
    whose centre could have a footprint point outside: the bilinear ESDF is sqrt(2)-Lipschitz
    (each axis of a cell changes by at most its spacing), so a centre deeper inside than
    ``margin_m + sqrt(2) * half diagonal`` has C = 0. With a gradient (guidance) every step is
    looked up, so the gradient is summed as it always was.
    """
    lookup = functools.partial(esdf_lookup_torch, tctx.esdf_quad.to(ego.dtype),
                               tuple(tctx.esdf_values.shape), tctx.esdf_origin.to(ego.dtype),
                               tctx.esdf_inv_res.to(ego.dtype))

    def worst(states):  # [B, T, 4] -> [B, T]: the footprint's worst point, shrunk by the margin
        return (lookup(footprint_points_torch(states, tctx.ego_size)).amax(-1)
                + margin_m).clamp_min(0.0)

    if ego.requires_grad and torch.is_grad_enabled():
        return worst(ego)
    half_diag = 0.5 * torch.hypot(tctx.ego_size[0], tctx.ego_size[1]).to(ego.dtype)
    near = lookup(ego[..., :2]) > -(margin_m + math.sqrt(2.0) * half_diag + 1e-3)  # [B, T]
    out = ego.new_zeros(ego.shape[:2])
    bi, ti = near.nonzero(as_tuple=True)
    return out.index_put((bi, ti), worst(ego[bi, ti][None])[0])


@objective("drivable", weight=30.0, params=DrivableParams, casadi_rtol=0.25)
def drivable(ego, tctx, p: DrivableParams):
    """Footprint outside the drivable area (eq:guidance_drivable) -> [B] >= 0."""
    c = violation(ego, tctx, p.margin_m)
    return psi1_torch(p.gain * c).sum(-1) / ((c > 0).sum(-1) + p.eps)


@drivable.casadi
def _drivable_casadi(ego, cctx, p: DrivableParams):
    """Smooth twin: b-spline ESDF, smooth max over the footprint, soft count C / (C + s)."""
    c, s = ca.cos(ego[:, 2]), ca.sin(ego[:, 2])
    length, width = cctx.ego_size[0], cctx.ego_size[1]
    vals = []
    for ul, uw in FOOTPRINT_UNITS:
        px = ego[:, 0] + ul * length * c - uw * width * s
        py = ego[:, 1] + ul * length * s + uw * width * c
        vals.append(cctx.esdf(px, py))  # [T, 1]
    worst = ca.fmax(smooth_max_casadi(vals, p.casadi_sharpness_per_m) + p.margin_m, 0.0)
    count = ca.sum1(worst / (worst + p.casadi_count_scale_m))
    return ca.sum1(psi1_casadi(p.gain * worst)) / (count + p.eps)

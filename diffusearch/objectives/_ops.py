"""Small shared helpers of the objective terms (torch and CasADi), not public API."""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import torch

# footprint sample points in box units (along heading, to the left): 4 corners + 4 edge midpoints
FOOTPRINT_UNITS = np.array([[0.5, 0.5], [-0.5, 0.5], [-0.5, -0.5], [0.5, -0.5],
                            [0.5, 0.0], [0.0, 0.5], [-0.5, 0.0], [0.0, -0.5]])
FAR_M = 1.0e5  # where invalid agents are parked (local frame) so that they never count


PSI_LINEAR_FROM = 10.0  # Psi' continues linearly (C1) beyond this argument: finite in float32


def psi1_torch(x):
    """Psi(x) - 1 = e^x - x - 1 for x >= 0 (= 0 and flat at 0, precise near 0), continued
    linearly with slope e^10 - 1 beyond x = 10 so that far-off trajectories stay finite."""
    xm = PSI_LINEAR_FROM
    xc = x.clamp_max(xm)
    return (xc.expm1() - xc) + (math.expm1(xm)) * (x - xm).clamp_min(0.0)


def psi1_casadi(x):
    """CasADi twin of :func:`psi1_torch`."""
    xm = PSI_LINEAR_FROM
    xc = ca.fmin(x, xm)
    return ca.expm1(xc) - xc + math.expm1(xm) * ca.fmax(x - xm, 0.0)


def with_current(ego, state0):
    """Prepend the current state: ego [B, T, S], state0 [S] -> [B, T + 1, S] (torch)."""
    s0 = state0.to(ego.dtype).expand(ego.shape[0], 1, ego.shape[-1])
    return torch.cat([s0, ego], dim=1)


def footprint_points_torch(ego, size):
    """Ego footprint points: ego [B, T, 4], size [2] (length, width) -> [B, T, 8, 2]."""
    u = torch.as_tensor(FOOTPRINT_UNITS, dtype=ego.dtype, device=ego.device) * size.to(ego.dtype)
    c, s = torch.cos(ego[..., 2:3]), torch.sin(ego[..., 2:3])  # [B, T, 1]
    x = ego[..., 0:1] + u[:, 0] * c - u[:, 1] * s
    y = ego[..., 1:2] + u[:, 0] * s + u[:, 1] * c
    return torch.stack([x, y], dim=-1)


def esdf_corners(values):
    """[H, W] grid -> [H * W, 4] (v[i,j], v[i,j+1], v[i+1,j], v[i+1,j+1]) for one-gather lookups
    (last row/column repeated; the lookup never reads past them)."""
    v = torch.cat([values, values[-1:]], 0)
    v = torch.cat([v, v[:, -1:]], 1)
    return torch.stack([v[:-1, :-1], v[:-1, 1:], v[1:, :-1], v[1:, 1:]], -1).reshape(-1, 4)


def _bilinear_cell(shape, origin, inv_res, xy):
    """Flat index ``[...]`` of the cell holding each point (clamped to the grid) and the
    point's fractions ``fx, fy`` inside it (differentiable in ``xy``)."""
    h, w = shape
    g = (xy - origin) * inv_res
    gx = g[..., 0].clamp(0.0, w - 1.000001)
    gy = g[..., 1].clamp(0.0, h - 1.000001)
    j0 = gx.detach().floor()
    i0 = gy.detach().floor()
    return (i0 * w + j0).long(), gx - j0, gy - i0


def esdf_lookup_torch(quad, shape, origin, inv_res, xy):
    """Bilinear lookup (as :meth:`EsdfGrid.lookup`, clamped at the border), differentiable.

    Args:
        quad: [H * W, 4] from :func:`esdf_corners`; shape: (H, W);
        origin: [2] position of values[0, 0]; inv_res: [] 1 / resolution;
        xy: [..., 2] query points (same frame as origin).
    Returns:
        [...] signed distance [m].
    """
    idx, fx, fy = _bilinear_cell(shape, origin, inv_res, xy)
    # index_select: the same gather as quad[idx], ~3x faster than advanced indexing on the CPU
    q = torch.index_select(quad, 0, idx.reshape(-1)).view(*idx.shape, 4)  # [..., 4]
    return ((1 - fy) * ((1 - fx) * q[..., 0] + fx * q[..., 1])
            + fy * ((1 - fx) * q[..., 2] + fx * q[..., 3]))


def vector_corners(values):
    """[H, W, C] grid -> [H * W, 4, C], the four bilinear neighbours of each cell per channel."""
    return torch.stack([esdf_corners(values[..., k]) for k in range(values.shape[-1])], -1)


def vector_lookup_torch(quad, shape, origin, inv_res, xy):
    """Bilinear lookup of a vector grid (``quad [H * W, 4, C]`` from :func:`vector_corners`)
    at ``xy [..., 2]`` -> ``[..., C]``, clamped at the border, differentiable in ``xy``."""
    idx, fx, fy = _bilinear_cell(shape, origin, inv_res, xy)
    fx, fy = fx[..., None], fy[..., None]
    q = torch.index_select(quad, 0, idx.reshape(-1)).view(*idx.shape, *quad.shape[1:])
    return ((1 - fy) * ((1 - fx) * q[..., 0, :] + fx * q[..., 1, :])
            + fy * ((1 - fx) * q[..., 2, :] + fx * q[..., 3, :]))


def smooth_max_casadi(terms, k: float):
    """log-sum-exp smooth maximum of a list of same-shape MX (>= max, <= max + ln(n)/k)."""
    m = terms[0]
    for t in terms[1:]:
        m = ca.fmax(m, t)
    acc = 0
    for t in terms:
        acc = acc + ca.exp(k * (t - m))
    return m + ca.log(acc) / k

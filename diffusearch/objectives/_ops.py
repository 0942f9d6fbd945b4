"""Small shared helpers of the objective terms (torch and CasADi), not public API."""

from __future__ import annotations

import numpy as np

# footprint sample points in box units (along heading, to the left): 4 corners + 4 edge midpoints
FOOTPRINT_UNITS = np.array([[0.5, 0.5], [-0.5, 0.5], [-0.5, -0.5], [0.5, -0.5],
                            [0.5, 0.0], [0.0, 0.5], [-0.5, 0.0], [0.0, -0.5]])
FAR_M = 1.0e5  # where invalid agents are parked (local frame) so that they never count


def psi1_torch(x):
    """Psi(x) - 1 = e^x - x - 1 (>= 0, = 0 and flat at 0), precise near 0."""
    import torch

    return torch.expm1(x) - x


def psi1_casadi(x):
    """CasADi twin of :func:`psi1_torch`."""
    import casadi as ca

    return ca.expm1(x) - x


def with_current(ego, state0):
    """Prepend the current state: ego [B, T, S], state0 [S] -> [B, T + 1, S] (torch)."""
    import torch

    s0 = state0.to(ego.dtype).expand(ego.shape[0], 1, ego.shape[-1])
    return torch.cat([s0, ego], dim=1)


def footprint_points_torch(ego, size):
    """Ego footprint points: ego [B, T, 4], size [2] (length, width) -> [B, T, 8, 2]."""
    import torch

    u = torch.as_tensor(FOOTPRINT_UNITS, dtype=ego.dtype, device=ego.device) * size.to(ego.dtype)
    c, s = torch.cos(ego[..., 2:3]), torch.sin(ego[..., 2:3])  # [B, T, 1]
    x = ego[..., 0:1] + u[:, 0] * c - u[:, 1] * s
    y = ego[..., 1:2] + u[:, 0] * s + u[:, 1] * c
    return torch.stack([x, y], dim=-1)


def esdf_lookup_torch(values, origin, inv_res, xy):
    """Bilinear lookup (as :meth:`EsdfGrid.lookup`, clamped at the border), differentiable.

    Args:
        values: [H, W] signed distance [m]; origin: [2] position of values[0, 0];
        inv_res: [] 1 / resolution; xy: [..., 2] query points (same frame as origin).
    Returns:
        [...] signed distance [m].
    """
    import torch

    h, w = values.shape
    g = (xy - origin) * inv_res
    gx = g[..., 0].clamp(0.0, w - 1.000001)
    gy = g[..., 1].clamp(0.0, h - 1.000001)
    j0 = gx.detach().floor()
    i0 = gy.detach().floor()
    fx, fy = gx - j0, gy - i0
    j0, i0 = j0.long(), i0.long()
    flat = values.reshape(-1)
    k = i0 * w + j0
    v00, v01 = flat[k], flat[k + 1]
    v10, v11 = flat[k + w], flat[k + w + 1]
    return (1 - fy) * ((1 - fx) * v00 + fx * v01) + fy * ((1 - fx) * v10 + fx * v11)


def smooth_max_casadi(terms, k: float):
    """log-sum-exp smooth maximum of a list of same-shape MX (>= max, <= max + ln(n)/k)."""
    import casadi as ca

    m = terms[0]
    for t in terms[1:]:
        m = ca.fmax(m, t)
    acc = 0
    for t in terms:
        acc = acc + ca.exp(k * (t - m))
    return m + ca.log(acc) / k

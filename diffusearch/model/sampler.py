"""The sampling loop, written out (STYLE principle 5): noise -> joint x0 with the current states pinned.

The loop knows the denoiser only as a function ``(x_t, t) -> x0``, the scheduler only through
``timesteps`` and ``step``, and guidance only as a function ``(x0, t) -> x0``.
"""

from __future__ import annotations

import time

from dataclasses import dataclass
from functools import lru_cache
from typing import Callable, Literal

import torch

from diffusearch.model.scheduler import SolverState, VPSchedule, step

X0Fn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]  # (x_t [B,K,T1,4], t [B]) -> x0
GuideFn = Callable[[torch.Tensor, float], torch.Tensor]  # (x0 [B,K,T1,4], t) -> guided x0


@dataclass(frozen=True)
class SamplerConfig:
    """Number of solver steps, the solver, and the scale of the initial noise."""

    steps: int = 10
    solver: Literal["ddim", "dpmpp2m"] = "ddim"
    temperature: float = 1.0
    smooth_degree: int = 6  # >0: project every x0 onto polynomials of this degree in time

    def __post_init__(self):
        if not 1 <= self.steps <= 1000:
            raise ValueError(f"SamplerConfig.steps must be in [1, 1000], got {self.steps}")
        if self.solver not in ("ddim", "dpmpp2m"):
            raise ValueError(f"SamplerConfig.solver: unknown {self.solver!r} (ddim | dpmpp2m)")
        if self.temperature < 0:
            raise ValueError("SamplerConfig.temperature must be >= 0")
        if not 0 <= self.smooth_degree <= 20:
            raise ValueError("SamplerConfig.smooth_degree must be in [0, 20]")


@lru_cache(maxsize=8)
def smoothing_projection(horizon: int, degree: int) -> torch.Tensor:
    """``[T1, T1]`` least-squares projection onto ``c + sum_k a_k tau^k`` (k = 1..degree,
    tau = step / (T1 - 1)) that keeps step 0 fixed: applied along the time axis it removes
    jitter from an x0 prediction while leaving the pinned present untouched (cached: treat the
    returned tensor as read-only)."""
    tau = torch.linspace(0.0, 1.0, horizon, dtype=torch.float64)
    phi = torch.stack([tau[1:] ** k for k in range(1, degree + 1)], -1)  # [T, D]
    q, _ = torch.linalg.qr(phi)
    p = torch.zeros(horizon, horizon, dtype=torch.float64)
    proj = q @ q.T  # [T, T] on the increments x[1:] - x[0]
    p[0, 0] = 1.0
    p[1:, 1:] = proj
    p[1:, 0] = 1.0 - proj.sum(1)  # x[t] = x0 + P (x[1:] - x0)
    return p.float()


def sample(x0_fn: X0Fn, current: torch.Tensor, schedule: VPSchedule, cfg: SamplerConfig,
           generator: torch.Generator | None = None, guide: GuideFn | None = None,
           horizon: int = 81, deadline: float | None = None) -> torch.Tensor:
    """Draw joint trajectories.

    Args:
        x0_fn: the denoiser as ``(x_t, t) -> x0`` (normalised units).
        current: [B, K, 4] normalised current states; pinned at step 0 of every iterate.
        schedule: noise schedule.
        cfg: sampler configuration.
        generator: torch RNG for the initial noise (seeded by the caller).
        guide: optional ``(x0, t) -> x0`` applied to every x0 prediction.
        horizon: T1, steps including the current one.
        deadline: ``time.perf_counter()`` time after which no further solver step starts
            (anytime): the latest (guided) x0 prediction is returned instead of the final
            sample. None (default): all ``cfg.steps`` steps.
    Returns:
        [B, K, T1, 4] final clean sample (step 0 equals ``current``).
    """
    b, k, c = current.shape
    x = torch.randn((b, k, horizon, c), generator=generator, dtype=current.dtype) * cfg.temperature
    x[:, :, 0] = current
    ts = schedule.timesteps(cfg.steps).tolist()
    state = SolverState()
    proj = smoothing_projection(horizon, cfg.smooth_degree) if cfg.smooth_degree else None
    for t, s in zip(ts[:-1], ts[1:]):
        x0 = x0_fn(x, torch.full((b,), t, dtype=current.dtype))
        x0 = torch.cat([current[:, :, None], x0[:, :, 1:]], 2)
        if proj is not None:
            x0 = proj @ x0  # [T1, T1] @ [B, K, T1, C]
        if guide is not None:
            x0 = guide(x0, t)
        if deadline is not None and time.perf_counter() >= deadline:
            return x0  # anytime: the clean estimate of this step (its present is pinned)
        x, state = step(schedule, x, x0, t, s, state, cfg.solver)
        x[:, :, 0] = current  # pin the present (it is observed, not generated)
    return x

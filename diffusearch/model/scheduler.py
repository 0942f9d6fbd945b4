"""VP-SDE noise schedule (linear beta, as Diffusion Planner) with DDIM / DPM-Solver++(2M) steps.

Continuous diffusion time t in [0, 1]: ``x_t = alpha(t) x0 + sigma(t) eps`` with
``log alpha(t) = -0.25 t^2 (b1 - b0) - 0.5 t b0`` and ``sigma = sqrt(1 - alpha^2)``
(Song et al. 2021, VP-SDE). The denoiser predicts x0; the scheduler owns the time grid and the
update rule (STYLE principle 5), nothing else.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import torch


@dataclass(frozen=True)
class VPSchedule:
    """VP-SDE schedule; ``t_min`` is the smallest training/sampling time."""

    beta_min: float = 0.1
    beta_max: float = 20.0
    t_min: float = 1e-3

    def alpha(self, t: torch.Tensor) -> torch.Tensor:
        """Signal scale alpha(t) for t [...] -> [...]."""
        return torch.exp(-0.25 * t**2 * (self.beta_max - self.beta_min) - 0.5 * t * self.beta_min)

    def sigma(self, t: torch.Tensor) -> torch.Tensor:
        """Noise scale sigma(t) = sqrt(1 - alpha(t)^2)."""
        return torch.sqrt(torch.clamp(1.0 - self.alpha(t) ** 2, min=0.0))

    def add_noise(self, x0: torch.Tensor, t: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """Forward process: x0 [B, ...], t [B], noise like x0 -> x_t."""
        shape = (-1,) + (1,) * (x0.dim() - 1)
        return self.alpha(t).view(shape) * x0 + self.sigma(t).view(shape) * noise

    def timesteps(self, steps: int) -> torch.Tensor:
        """Sampling grid ``[steps + 1]`` from 1 down to 0 (uniform in t; the last is clean)."""
        if steps < 1:
            raise ValueError(f"timesteps: steps must be >= 1, got {steps}")
        t = torch.linspace(1.0, self.t_min, steps)
        return torch.cat([t, torch.zeros(1)])


@dataclass(frozen=True)
class SolverState:
    """What DPM-Solver++(2M) carries between steps: the previous x0 and its step size h."""

    x0_prev: torch.Tensor | None = None
    h_prev: float | None = None


def _alpha_sigma(sched: VPSchedule, t: float) -> tuple[float, float]:
    """alpha(t), sigma(t) as Python floats (the solver's per-step scalars; no tensor ops)."""
    a = math.exp(-0.25 * t * t * (sched.beta_max - sched.beta_min) - 0.5 * t * sched.beta_min)
    return a, math.sqrt(max(1.0 - a * a, 0.0))


def _lam(sched: VPSchedule, t: float) -> float:
    """Half log-SNR lambda(t) = log(alpha / sigma) (inf at t = 0)."""
    a, s = _alpha_sigma(sched, float(t))
    return math.log(a / s) if s > 0 else float("inf")


def step(sched: VPSchedule, x_t: torch.Tensor, x0: torch.Tensor, t: float, s: float,
         state: SolverState = SolverState(),
         solver: Literal["ddim", "dpmpp2m"] = "dpmpp2m") -> tuple[torch.Tensor, SolverState]:
    """One update from time t to s < t given the (possibly guided) x0 prediction at t.

    DDIM (eta = 0) equals first-order DPM-Solver++:
    ``x_s = sigma_s / sigma_t x_t - alpha_s (e^{-h} - 1) x0`` with ``h = lambda_s - lambda_t``
    (Lu et al. 2022, DPM-Solver++ eq. 8); the 2M variant replaces x0 by
    ``(1 + 1/(2r)) x0 - 1/(2r) x0_prev`` with ``r = h_prev / h`` (Algorithm 2), and falls back to
    first order on the first and the final (s = 0) step.
    """
    a_t, sg_t = _alpha_sigma(sched, float(t))
    a_s, sg_s = _alpha_sigma(sched, float(s))
    ratio = sg_s / sg_t
    exp_neg_h = (sg_s * a_t) / (a_s * sg_t)
    d = x0
    h = _lam(sched, s) - _lam(sched, t)
    if solver == "dpmpp2m" and state.x0_prev is not None and s > 0 and state.h_prev:
        r = state.h_prev / h
        d = (1 + 0.5 / r) * x0 - (0.5 / r) * state.x0_prev
    elif solver not in ("ddim", "dpmpp2m"):
        raise ValueError(f"step: unknown solver {solver!r} (ddim | dpmpp2m)")
    x_s = ratio * x_t - a_s * (exp_neg_h - 1.0) * d
    return x_s, SolverState(x0_prev=x0, h_prev=h if s > 0 else None)

"""Training loss of the joint diffusion model (used by the trainer and the model benchmarks)."""

from __future__ import annotations

import torch

from diffusearch.model.denoiser import JointModel
from diffusearch.model.scheduler import VPSchedule


def diffusion_loss(net: JointModel, sched: VPSchedule, batch: dict,
                   gen: torch.Generator) -> tuple[torch.Tensor, dict]:
    """Masked x0-MSE (normalised units) of ego and neighbours; returns (loss, parts)."""
    x0 = net.normalize_target(batch["target"], batch)
    mask = batch["target_mask"].float()
    b = x0.shape[0]
    t = sched.t_min + (1 - sched.t_min) * torch.rand(b, generator=gen)
    noise = torch.randn(x0.shape, generator=gen)
    x_t = sched.add_noise(x0, t, noise)
    x_t[:, :, 0] = x0[:, :, 0]  # the present is pinned, never noised
    tokens, tmask = net.encode(batch)
    pred = net.denoiser(x_t, t, tokens, tmask, batch["target_mask"][:, :, 0])
    err = ((pred - x0) ** 2).mean(-1)[:, :, 1:] * mask[:, :, 1:]  # [B, K, T]
    ego = err[:, 0].sum() / mask[:, 0, 1:].sum().clamp(min=1)
    nb = err[:, 1:].sum() / mask[:, 1:, 1:].sum().clamp(min=1)
    return ego + nb, {"ego": float(ego.detach()), "nb": float(nb.detach())}

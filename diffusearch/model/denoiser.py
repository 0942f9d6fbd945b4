"""Scene encoder and DiT denoiser (paper 3.1): ``(x_t, t, scene tokens) -> x0``.

The network never knows the sampler (STYLE principle 5): it maps a noisy, normalised joint
trajectory ``x_t [B, K, T1, 4]`` at diffusion time ``t [B]`` (in (0, 1]) and the encoded scene to a
prediction of the clean trajectory ``x0 [B, K, T1, 4]`` (same normalised ego frame).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from functools import lru_cache
from typing import cast

import torch
import torch.nn.functional as F
from torch import nn

from diffusearch.scene import features as ft


@dataclass(frozen=True)
class ModelConfig:
    """Sizes of the encoder and the DiT (defaults: ~1.9 M parameters)."""

    d_model: int = 128
    heads: int = 4
    encoder_layers: int = 2
    dit_layers: int = 4
    mlp_ratio: float = 4.0
    dropout: float = 0.0

    def __post_init__(self):
        for k in ("d_model", "heads", "encoder_layers", "dit_layers"):
            if int(getattr(self, k)) <= 0:
                raise ValueError(f"ModelConfig.{k} must be > 0")
        if self.d_model % self.heads:
            raise ValueError("ModelConfig.d_model must be divisible by heads")

    def to_dict(self) -> dict:
        return asdict(self)


def _mlp(i: int, d: int, o: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(i, d), nn.GELU(), nn.Linear(d, o))


class SceneEncoder(nn.Module):
    """Per-agent and per-lane token MLPs followed by a transformer fusion.

    Output: tokens ``[B, A + L, d]`` and a padding mask ``[B, A + L]`` (True = valid); the first
    A tokens are the agent slots (slot 0 = ego).
    """

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        d = cfg.d_model
        h1 = ft.HISTORY_STEPS + 1
        self.agent = _mlp(h1 * ft.AGENT_FEATURES + ft.STATIC_FEATURES, 2 * d, d)
        self.lane = _mlp(ft.LANE_POINTS * ft.LANE_FEATURES + ft.LANE_ATTRS, 2 * d, d)
        self.kind = nn.Parameter(torch.zeros(2, d))  # 0 agent, 1 lane
        layer = nn.TransformerEncoderLayer(d, cfg.heads, int(cfg.mlp_ratio * d), cfg.dropout,
                                           activation="gelu", batch_first=True, norm_first=True)
        self.fusion = nn.TransformerEncoder(layer, cfg.encoder_layers, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(d)

    def forward(self, agents, agents_static, agents_mask, lanes, lanes_attrs, lanes_mask):
        """Shapes as in :class:`~diffusearch.scene.features.SceneTensors` with batch axis B."""
        b = agents.shape[0]
        a_tok = self.agent(torch.cat([agents.reshape(b, agents.shape[1], -1), agents_static], -1))
        l_tok = self.lane(torch.cat([lanes.reshape(b, lanes.shape[1], -1), lanes_attrs], -1))
        tok = torch.cat([a_tok + self.kind[0], l_tok + self.kind[1]], 1)
        mask = torch.cat([agents_mask, lanes_mask], 1)
        tok = self.fusion(tok, src_key_padding_mask=~mask)
        return self.norm(tok) * mask[..., None], mask


@lru_cache(maxsize=4)
def _frequencies(half: int) -> torch.Tensor:
    return torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32) / half)


def timestep_embedding(t: torch.Tensor, dim: int) -> torch.Tensor:
    """Sinusoidal embedding of diffusion time ``t [B]`` in (0, 1] -> ``[B, dim]``."""
    arg = 1000.0 * t[:, None].float() * _frequencies(dim // 2)[None]
    return torch.cat([torch.cos(arg), torch.sin(arg)], -1)


def attention_bias(mask: torch.Tensor) -> torch.Tensor:
    """[B, M] bool key mask (True = valid) -> [B, 1, 1, M] additive float bias (0 / -inf)."""
    zero = torch.zeros((), dtype=torch.float32)
    return torch.where(mask, zero, torch.tensor(float("-inf")))[:, None, None, :]


class _Attention(nn.Module):
    def __init__(self, d: int, heads: int, cross: bool):
        super().__init__()
        self.h = heads
        self.q = nn.Linear(d, d)
        self.kv = nn.Linear(d, 2 * d)
        self.o = nn.Linear(d, d)

    def keys_values(self, ctx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """ctx [B, M, d] -> keys and values [B, heads, M, d / heads]."""
        b, m, d = ctx.shape
        k, v = self.kv(ctx).view(b, m, 2, self.h, d // self.h).permute(2, 0, 3, 1, 4)
        return k, v

    def attend(self, x, k, v, bias):
        """x [B, N, d] queries against precomputed keys/values; bias from :func:`attention_bias`."""
        b, n, d = x.shape
        q = self.q(x).view(b, n, self.h, d // self.h).transpose(1, 2)
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=bias)
        return self.o(out.transpose(1, 2).reshape(b, n, d))

    def fused_qkv(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Weight and bias of q and kv stacked, for self-attention in one matmul."""
        return torch.cat([self.q.weight, self.kv.weight]), torch.cat([self.q.bias, self.kv.bias])

    def self_attend(self, x, qkv: tuple[torch.Tensor, torch.Tensor], bias):
        """Self-attention of x [B, N, d] with the :meth:`fused_qkv` projection."""
        b, n, d = x.shape
        q, k, v = F.linear(x, *qkv).view(b, n, 3, self.h, d // self.h).permute(2, 0, 3, 1, 4)
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=bias)
        return self.o(out.transpose(1, 2).reshape(b, n, d))


@dataclass
class DenoiserContext:
    """What stays fixed across the solver steps of one sample: the scene tokens' keys/values of
    every cross-attention, the agents' scene-token term, the attention biases, and the stacked
    weights that let each step run one matmul where the blocks would run several."""

    scene_kv: list  # per block: (keys, values) [B, heads, M, d / heads]
    self_qkv: list  # per block: stacked (weight, bias) of the self-attention q and kv
    ada: tuple  # (weight, bias) of every block's adaLN projection and the final one, stacked
    scene_bias: torch.Tensor  # [B, 1, 1, M]
    agent_bias: torch.Tensor  # [B, 1, 1, K]
    agent_term: torch.Tensor  # [B, K, d]


class DiTBlock(nn.Module):
    """adaLN-Zero block: self-attention over agent tokens, cross-attention to scene tokens, MLP."""

    def __init__(self, d: int, heads: int, mlp_ratio: float):
        super().__init__()
        self.n1, self.n2, self.n3 = (nn.LayerNorm(d, elementwise_affine=False) for _ in range(3))
        self.self_attn = _Attention(d, heads, cross=False)
        self.cross_attn = _Attention(d, heads, cross=True)
        self.mlp = _mlp(d, int(mlp_ratio * d), d)
        self.ada = nn.Linear(d, 9 * d)
        nn.init.zeros_(self.ada.weight)
        nn.init.zeros_(self.ada.bias)

    def forward(self, x, mod, agent_bias, self_qkv, scene_kv, scene_bias):
        """x [B, K, d] agent tokens; mod [B, 1, 9d] this block's adaLN output (``ada`` of the
        time conditioning); biases from :func:`attention_bias`; self_qkv the self-attention's
        fused projection; scene_kv the cross-attention keys/values of the scene tokens."""
        sh1, sc1, g1, sh2, sc2, g2, sh3, sc3, g3 = mod.chunk(9, -1)
        h = self.n1(x) * (1 + sc1) + sh1
        x = x + g1 * self.self_attn.self_attend(h, self_qkv, agent_bias)
        h = self.n2(x) * (1 + sc2) + sh2
        x = x + g2 * self.cross_attn.attend(h, *scene_kv, scene_bias)
        h = self.n3(x) * (1 + sc3) + sh3
        return x + g3 * self.mlp(h)


class Denoiser(nn.Module):
    """DiT over the K predicted agents: ``forward(x_t, t, scene, scene_mask, agent_mask) -> x0``.

    Args of forward:
        x_t: [B, K, T1, 4] noisy normalised trajectories (step 0 = current, pinned by the sampler).
        t: [B] diffusion time in (0, 1].
        scene: [B, A + L, d] encoder tokens (the first K are the predicted agents' own tokens).
        scene_mask: [B, A + L] bool.
        agent_mask: [B, K] bool, predicted slot holds an agent.
    Returns:
        [B, K, T1, 4] prediction of the clean normalised trajectory.
    """

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        d = cfg.d_model
        self.k = 1 + ft.PRED_NEIGHBOURS
        self.t1 = ft.HORIZON_STEPS + 1
        self.inp = _mlp(self.t1 * ft.TARGET_FEATURES, 2 * d, d)
        self.agent_proj = nn.Linear(d, d)
        self.slot = nn.Parameter(torch.zeros(2, d))  # 0 ego, 1 neighbour
        self.time = _mlp(d, d, d)
        self.blocks = nn.ModuleList(DiTBlock(d, cfg.heads, cfg.mlp_ratio)
                                    for _ in range(cfg.dit_layers))
        self.final_norm = nn.LayerNorm(d, elementwise_affine=False)
        self.final_ada = nn.Linear(d, 2 * d)
        self.out = nn.Linear(d, self.t1 * ft.TARGET_FEATURES)
        nn.init.zeros_(self.final_ada.weight)
        nn.init.zeros_(self.final_ada.bias)

    def context(self, scene, scene_mask, agent_mask) -> DenoiserContext:
        """The step-independent part of the forward pass (computed once per sample)."""
        k = agent_mask.shape[1]
        slot = torch.cat([self.slot[:1], self.slot[1:].expand(k - 1, -1)], 0)
        blocks = cast("list[DiTBlock]", self.blocks)  # the nn.ModuleList, typed for the checker
        return DenoiserContext(
            scene_kv=[blk.cross_attn.keys_values(scene) for blk in blocks],
            self_qkv=[blk.self_attn.fused_qkv() for blk in blocks],
            ada=(torch.cat([*(blk.ada.weight for blk in blocks), self.final_ada.weight]),
                 torch.cat([*(blk.ada.bias for blk in blocks), self.final_ada.bias])),
            scene_bias=attention_bias(scene_mask), agent_bias=attention_bias(agent_mask),
            agent_term=self.agent_proj(scene[:, :k]) + slot)

    def step(self, x_t, t, ctx: DenoiserContext):
        """x0 prediction for x_t [B, K, T1, 4] at time t [B] given a :meth:`context`."""
        b, k = x_t.shape[:2]
        x = self.inp(x_t.reshape(b, k, -1)) + ctx.agent_term
        c = self.time(timestep_embedding(t, x.shape[-1]))
        d = x.shape[-1]
        widths = [9 * d] * len(self.blocks) + [2 * d]
        mods = F.linear(F.silu(c), *ctx.ada)[:, None].split(widths, -1)
        for blk, mod, qkv, kv in zip(self.blocks, mods, ctx.self_qkv, ctx.scene_kv):
            x = blk(x, mod, ctx.agent_bias, qkv, kv, ctx.scene_bias)
        sh, sc = mods[-1].chunk(2, -1)
        x = self.final_norm(x) * (1 + sc) + sh
        return self.out(x).view(b, k, self.t1, ft.TARGET_FEATURES)

    def forward(self, x_t, t, scene, scene_mask, agent_mask):
        return self.step(x_t, t, self.context(scene, scene_mask, agent_mask))


def cv_offset(cur: torch.Tensor, dt_s: float = 0.1) -> torch.Tensor:
    """cur [B, K, 7] current agent features (x, y, cos, sin, vx, vy, valid) -> ``[B, K, T1, 4]``
    constant-velocity positions at steps 0..T (cos/sin channels 0; zero for empty slots)."""
    t = torch.arange(ft.HORIZON_STEPS + 1, dtype=cur.dtype) * dt_s
    xy = cur[..., None, 0:2] + cur[..., None, 4:6] * t[:, None]
    return torch.cat([xy, torch.zeros_like(xy)], -1) * cur[..., None, 6:7]


def _slots_used(mask: torch.Tensor) -> int:
    """1 + the largest index of a valid slot in any batch item ([B, N] bool; 0 if none)."""
    idx = torch.arange(1, mask.shape[1] + 1)
    return int((mask * idx).max()) if mask.numel() else 0


def trim_padding(b: dict) -> dict:
    """Drop the trailing agent/lane slots that are empty in every batch item (features fill
    slots nearest first; augmentation may empty slots in between, which stay, masked); keeps at
    least the K predicted agent slots."""
    na = max(_slots_used(b["agents_mask"]), 1 + ft.PRED_NEIGHBOURS)
    nl = max(_slots_used(b["lanes_mask"]), 1)
    out = dict(b)
    for k in ("agents", "agents_static", "agents_mask"):
        out[k] = b[k][:, :na]
    for k in ("lanes", "lanes_attrs", "lanes_mask"):
        out[k] = b[k][:, :nl]
    return out


class JointModel(nn.Module):
    """Encoder + denoiser with the normalisation statistics as buffers (saved with the weights)."""

    # buffers (registered in __init__)
    target_mean: torch.Tensor
    target_std: torch.Tensor
    agent_mean: torch.Tensor
    agent_std: torch.Tensor
    lane_mean: torch.Tensor
    lane_std: torch.Tensor

    def __init__(self, cfg: ModelConfig = ModelConfig()):
        super().__init__()
        self.cfg = cfg
        self.encoder = SceneEncoder(cfg)
        self.denoiser = Denoiser(cfg)
        self.register_buffer("target_mean", torch.zeros(ft.TARGET_FEATURES))
        self.register_buffer("target_std", torch.ones(ft.TARGET_FEATURES))
        self.register_buffer("agent_mean", torch.zeros(ft.AGENT_FEATURES))
        self.register_buffer("agent_std", torch.ones(ft.AGENT_FEATURES))
        self.register_buffer("lane_mean", torch.zeros(ft.LANE_FEATURES))
        self.register_buffer("lane_std", torch.ones(ft.LANE_FEATURES))

    def set_stats(self, stats: dict) -> None:
        """Copy normalisation statistics ({name: [C] array}) into the buffers."""
        for k, v in stats.items():
            getattr(self, k).copy_(torch.as_tensor(v, dtype=torch.float32))

    def cv_offset(self, b: dict) -> torch.Tensor:
        """Constant-velocity extrapolation of the K predicted agents, ``[B, K, T1, 4]`` (x, y from
        the current position and velocity; 0 for cos/sin): targets are residuals to it."""
        return cv_offset(b["agents"][:, : 1 + ft.PRED_NEIGHBOURS, -1])

    def normalize_target(self, x: torch.Tensor, b: dict) -> torch.Tensor:
        """Ego-frame (x, y, cos, sin) ``[B, K, T1, 4]`` -> normalised CV residual."""
        return (x - self.cv_offset(b) - self.target_mean) / self.target_std

    def denormalize_target(self, xn: torch.Tensor, b: dict) -> torch.Tensor:
        """Inverse of :meth:`normalize_target`."""
        return xn * self.target_std + self.target_mean + self.cv_offset(b)

    def encode(self, b: dict):
        """Scene tokens from a dict of batched SceneTensors tensors (see features.as_torch)."""
        b = trim_padding(b)
        am = b["agents"][..., -1:]  # valid flag
        agents = torch.cat([((b["agents"][..., :-1] - self.agent_mean[:-1]) / self.agent_std[:-1]),
                            am], -1) * am
        lm = b["lanes_mask"][:, :, None, None]
        lanes = (b["lanes"] - self.lane_mean) / self.lane_std * lm
        return self.encoder(agents, b["agents_static"], b["agents_mask"], lanes,
                            b["lanes_attrs"], b["lanes_mask"])

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())

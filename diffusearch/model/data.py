"""Training/validation data for the model: scenes -> cached feature tensors, statistics, augmentation.

Scenes come from the real recordings (``diffusearch.data.load_scenes``, split by recording) and
the synthetic suite (``diffusearch.synthetic.suite``); features are computed once and cached as
``.npz`` so that epochs are cheap.
"""

from __future__ import annotations

from dataclasses import fields
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from diffusearch.data import load_scenes
from diffusearch.model.denoiser import cv_offset
from diffusearch.scene import features as ft
from diffusearch.synthetic import suite


def real_scenes(split: str, max_scenes: int | None = None, seed: int = 0,
                datasets=None, progress: bool = False, stride_s: float = 5.0) -> list:
    """Real scenes of ``split`` (start every ``stride_s`` along an ego track). Only the 8 s the
    features need are cut after the present."""
    return list(load_scenes(split=split, datasets=datasets, max_scenes=max_scenes, seed=seed,
                            stride_s=stride_s, max_future_steps=ft.HORIZON_STEPS))


def synthetic_scenes(n: int, seed: int = 0) -> list:
    """``n`` synthetic scenes from ``diffusearch.synthetic.suite`` ([] if not available)."""
    if n <= 0:
        return []
    return list(suite(n, seed=seed))


def featurize_all(scenes: list, progress: bool = False) -> dict:
    """Features of all scenes, stacked: {field: [N, ...] array} plus ``dataset`` [N] (str)."""
    it = tqdm(scenes, desc="features", disable=not progress, mininterval=5)
    items, names, sets = [], [], []
    for sc in it:
        items.append(ft.featurize(sc))
        names.append(sc.name)
        sets.append(sc.dataset)
    if not items:
        raise ValueError("featurize_all: no scenes (is the data loader or synthetic suite there?)")
    st = ft.collate(items)
    out = {f.name: getattr(st, f.name) for f in fields(ft.SceneTensors)}
    out["dataset"] = np.array(sets)
    out["name"] = np.array(names)
    return out


def save_cache(arrays: dict, path: str | Path) -> None:
    np.savez(path, **arrays)


def load_cache(path: str | Path) -> dict:
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def compute_stats(arr: dict) -> dict:
    """Per-channel mean/std of the targets' constant-velocity residuals (steps 1..T), agent
    history and lane features (masked)."""
    tm = arr["target_mask"][:, :, 1:]
    cur = torch.from_numpy(arr["agents"][:, : arr["target"].shape[1], -1].astype(np.float32))
    res = arr["target"] - cv_offset(cur).numpy()  # residual to constant velocity
    tgt = res[:, :, 1:][tm]  # [n, 4]
    av = arr["agents"][..., -1] > 0.5
    ag = arr["agents"][av]  # [n, 7]
    ln = arr["lanes"][arr["lanes_mask"]].reshape(-1, ft.LANE_FEATURES)

    def ms(x):
        return x.mean(0).astype(np.float32), np.maximum(x.std(0), 0.1).astype(np.float32)

    out = {}
    for name, x in (("target", tgt), ("agent", ag), ("lane", ln)):
        m, s = ms(x.astype(np.float64))
        out[f"{name}_mean"], out[f"{name}_std"] = m, s
    out["agent_mean"][-1], out["agent_std"][-1] = 0.0, 1.0  # the valid flag stays 0/1
    return out


_TORCH_FIELDS = [f.name for f in fields(ft.SceneTensors)]


def batch_from(arr: dict, idx: np.ndarray) -> dict:
    """Torch batch dict (as features.as_torch) of rows ``idx`` of a cached array dict."""
    out = {}
    for k in _TORCH_FIELDS:
        v = arr[k][idx]
        t = torch.from_numpy(np.ascontiguousarray(v))
        out[k] = t.float() if v.dtype.kind == "f" else t
    return out


def _pt(xy, c, s, dx, dy):
    """Points [B, ..., 2] into a frame at (dx, dy) rotated by h (c = cos h, s = sin h; [B])."""
    sh = (-1,) + (1,) * (xy.dim() - 2)
    x, y = xy[..., 0] - dx.view(sh), xy[..., 1] - dy.view(sh)
    c, s = c.view(sh), s.view(sh)
    return torch.stack([c * x + s * y, -s * x + c * y], -1)


def _vec(xy, c, s):
    z = torch.zeros_like(c)
    return _pt(xy, c, s, z, z)


def augment(batch: dict, gen: torch.Generator, prob: float = 0.5, pos_m: float = 0.5,
            heading_rad: float = 0.05, blend_steps: int = 20) -> dict:
    """Perturb the ego's current pose (Diffusion Planner style) without revealing the future.

    With probability ``prob`` per sample the current ego pose is moved by uniform noise
    (``pos_m`` [m], ``heading_rad``); the first ``blend_steps`` ego target steps blend linearly
    from the perturbed pose back to the recorded ones, so the model learns to return to the
    expert path. Everything is then re-expressed in the perturbed ego frame, so the present ego
    is again at the origin, heading 0, as at inference.
    """
    b = batch["target"].shape[0]
    on = (torch.rand(b, generator=gen) < prob).float()
    d = (torch.rand(b, 3, generator=gen) * 2 - 1) * torch.tensor([pos_m, pos_m, heading_rad])
    d = d * on[:, None]
    dx, dy, dh = d[:, 0], d[:, 1], d[:, 2]
    c, s = torch.cos(dh), torch.sin(dh)
    # 1. ego future: blend from the perturbed present back to the record
    tgt = batch["target"].clone()
    w = torch.clamp(1.0 - torch.arange(tgt.shape[2]).float() / blend_steps, min=0.0)  # [T1]
    m0 = batch["target_mask"][:, 0].float()
    h0 = torch.atan2(tgt[:, 0, :, 3], tgt[:, 0, :, 2]) + dh[:, None] * w
    tgt[:, 0, :, 0] += dx[:, None] * w * m0
    tgt[:, 0, :, 1] += dy[:, None] * w * m0
    tgt[:, 0, :, 2] = torch.where(m0 > 0, torch.cos(h0), tgt[:, 0, :, 2])
    tgt[:, 0, :, 3] = torch.where(m0 > 0, torch.sin(h0), tgt[:, 0, :, 3])
    agents = batch["agents"].clone()
    agents[:, 0, -1, 0:4] = tgt[:, 0, 0]
    # 2. re-express everything in the perturbed ego frame
    tm = batch["target_mask"][..., None].float()
    tgt = torch.cat([_pt(tgt[..., :2], c, s, dx, dy), _vec(tgt[..., 2:4], c, s)], -1) * tm
    av = agents[..., -1:]
    agents = torch.cat([_pt(agents[..., :2], c, s, dx, dy), _vec(agents[..., 2:4], c, s),
                        _vec(agents[..., 4:6], c, s), av], -1) * av
    ln = batch["lanes"]
    lm = batch["lanes_mask"][:, :, None, None].float()
    lanes = torch.cat([_pt(ln[..., :2], c, s, dx, dy), _vec(ln[..., 2:4], c, s),
                       _vec(ln[..., 4:6], c, s), _vec(ln[..., 6:8], c, s)], -1) * lm
    return dict(batch, target=tgt, agents=agents, lanes=lanes)


def truncate_lanes(batch: dict, gen: torch.Generator, prob: float = 0.3,
                   min_keep: float = 0.3) -> dict:
    """Cut lane windows short at random, as a drone map's edge does (augmentation).

    Each valid lane token is, with probability ``prob``, resampled over the first fraction
    ``f ~ U(min_keep, 1)`` of its window (the ego sits at 20 % of a full window, so at least
    some road ahead stays). The recorded vehicles drive on past a map's edge, so the model learns
    that a lane polyline ending ahead is not by itself a reason to stop.
    """
    lanes = batch["lanes"]
    b, n_l, n_p, c = lanes.shape
    cut = (torch.rand(b, n_l, generator=gen) < prob) & batch["lanes_mask"]
    f = torch.where(cut, min_keep + (1 - min_keep) * torch.rand(b, n_l, generator=gen),
                    torch.ones(b, n_l))
    pos = f[..., None] * torch.linspace(0.0, 1.0, n_p) * (n_p - 1)  # [B, L, P] point index
    i0 = pos.floor().long().clamp(max=n_p - 2)
    w = (pos - i0)[..., None]
    at = lambda i: lanes.gather(2, i[..., None].expand(-1, -1, -1, c))  # noqa: E731
    new = at(i0) * (1 - w) + at(i0 + 1) * w
    d = new[..., 6:8]
    new[..., 6:8] = d / d.norm(dim=-1, keepdim=True).clamp(min=1e-6)
    new = new * batch["lanes_mask"][:, :, None, None]
    return dict(batch, lanes=new)


def drop_outer_lane(batch: dict, gen: torch.Generator, prob: float = 0.5,
                    half_lane_m: float = 1.9, max_lanes: int = 6) -> dict:
    """Remove one outer lane of a multi-lane road, with the vehicles on it (augmentation).

    The training motorway has three lanes a direction and the model tied its predictions to
    that layout; removing the outermost lane token on one side that is not the ego's (and the
    agents driving in it) shows it the same traffic on a narrower road. Applied with
    probability ``prob`` to samples with 3..``max_lanes`` lane tokens, and only where the ego's
    recorded future stays out of the removed lane; neighbours whose recorded future enters it
    stay as inputs but leave the loss (their targets would run off the road). Lateral
    positions are read at the lane point nearest the ego (x = 0, ego frame).
    """
    lanes, lm = batch["lanes"], batch["lanes_mask"]
    b = lanes.shape[0]
    near = lanes[..., 0].abs().argmin(-1, keepdim=True)  # [B, L, 1] point nearest x = 0
    y = lanes[..., 1].gather(2, near)[..., 0]  # [B, L] lateral offset of each lane token
    far = torch.tensor(1e6)
    ego_lane = torch.where(lm, y.abs(), far).argmin(1)
    lo, hi = torch.where(lm, y, far).argmin(1), torch.where(lm, y, -far).argmax(1)
    pick_hi = torch.where(hi == ego_lane, False,
                          torch.where(lo == ego_lane, True, torch.rand(b, generator=gen) < 0.5))
    drop = torch.where(pick_hi, hi, lo)
    yd = y.gather(1, drop[:, None])  # [B, 1]
    tgt, tm = batch["target"], batch["target_mask"]
    ego_enters = (((tgt[:, 0, :, 1] - yd).abs() < half_lane_m + 0.6) & tm[:, 0]).any(1)
    n = lm.sum(1)
    on = ((torch.rand(b, generator=gen) < prob) & (n >= 3) & (n <= max_lanes)
          & (drop != ego_lane) & ~ego_enters)
    lanes_mask = lm & ~(on[:, None] & (torch.arange(lm.shape[1]) == drop[:, None]))
    cur = batch["agents"][:, :, -1]  # [B, A, 7]
    gone = on[:, None] & ((cur[..., 1] - yd).abs() < half_lane_m) & (cur[..., 6] > 0)
    gone[:, 0] = False  # never the ego
    k = tgt.shape[1]
    enters = on[:, None] & (((tgt[..., 1] - yd[..., None]).abs() < half_lane_m) & tm).any(-1)
    enters[:, 0] = False
    target_mask = tm & ~gone[:, :k, None]
    target_mask[:, :, 1:] &= ~enters[..., None]
    return dict(batch, lanes=lanes * lanes_mask[..., None, None], lanes_mask=lanes_mask,
                agents=batch["agents"] * ~gone[..., None, None],
                agents_mask=batch["agents_mask"] & ~gone, target_mask=target_mask)

"""``diffusearch train``: fit the joint diffusion model on the CPU within a time budget.

Data: real train recordings (split by recording, ``diffusearch.data``) plus synthetic scenes;
features are computed once and cached in ``OUT/cache_{train,val}.npz``. Loss: masked MSE of the
x0 prediction (ego term + neighbour term), VP-SDE noise, t ~ U(t_min, 1). Resumable: the weights
(safetensors) and optimiser state (``torch.load(weights_only=True)``) are written to ``OUT``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from dataclasses import replace
import math
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from diffusearch.model import data as md
from diffusearch.model.denoiser import JointModel, ModelConfig
from diffusearch.model.diffusion import WEIGHTS_DIR, DiffusionModel
from diffusearch.model.loss import diffusion_loss
from diffusearch.model.guidance import GuidanceConfig
from diffusearch.model.sampler import SamplerConfig
from diffusearch.model.scheduler import VPSchedule


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--minutes", type=float, default=30.0, help="wall-clock training budget")
    p.add_argument("--out", type=Path, required=True, help="output/checkpoint directory")
    p.add_argument("--resume", action="store_true", help="continue from OUT's checkpoint")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--lr", type=float, default=5e-4)
    p.add_argument("--threads", type=int, default=2, help="torch intra-op threads")
    p.add_argument("--max-real", type=int, default=None, help="cap on real train scenes")
    p.add_argument("--stride-s", type=float, default=1.0,
                   help="spacing of training scene start times along an ego track [s]")
    p.add_argument("--init-from", type=Path, default=None,
                   help="start from these weights (and their normalisation) with a fresh optimiser")
    p.add_argument("--dropout", type=float, default=0.0)
    p.add_argument("--truncate-lanes", type=float, default=0.0,
                   help="probability that a lane window is cut short (map-edge augmentation)")
    p.add_argument("--drop-lanes", type=float, default=0.0,
                   help="probability that one outer lane and its vehicles are removed from a "
                        "multi-lane road (lane-count augmentation)")
    p.add_argument("--max-val", type=int, default=600, help="cap on real val scenes")
    p.add_argument("--synthetic", type=int, default=100, help="synthetic train scenes")
    p.add_argument("--val-every-s", type=float, default=180.0)
    p.add_argument("--d-model", type=int, default=128)
    p.add_argument("--dit-layers", type=int, default=4)
    p.add_argument("--encoder-layers", type=int, default=2)
    p.add_argument("--rebuild-cache", action="store_true")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--ship", action="store_true",
                   help="copy OUT/best into diffusearch/model/weights with a model card")
    p.add_argument("--ship-only", action="store_true", help="only ship an existing OUT/best")
    p.add_argument("--ship-temperature", type=float, default=1.0,
                   help="initial-noise scale stored in the shipped sampler config")
    p.add_argument("--ship-checkpoint", default="best", choices=("best", "last"))
    p.add_argument("--val-temperature", type=float, default=0.0,
                   help="initial-noise scale of the validation samples (0: deterministic, as "
                        "shipped)")
    p.add_argument("--card-notes", type=Path, default=None,
                   help="markdown appended to MODEL_CARD.md as its Notes section")


def _cached(path: Path, build, rebuild: bool) -> dict:
    if path.is_file() and not rebuild:
        return md.load_cache(path)
    arr = build()
    md.save_cache(arr, path)
    return arr


def build_data(out: Path, seed: int, max_real: int | None, max_val: int, n_synth: int,
               rebuild: bool = False, progress: bool = True,
               stride_s: float = 1.0) -> tuple[dict, dict]:
    """(train arrays, val arrays), cached in ``out``. Val = real val split (+ synthetic if no
    real data is available); train scenes start every ``stride_s`` along each ego track."""

    def train():
        sc = md.real_scenes("train", max_real, seed, stride_s=stride_s) + \
            md.synthetic_scenes(n_synth, seed)
        return md.featurize_all(sc, progress)

    def val():
        sc = md.real_scenes("val", max_val, seed + 1)
        if not sc:
            sc = md.synthetic_scenes(max(64, n_synth // 5), seed + 10_000)
        return md.featurize_all(sc, progress)

    return _cached(out / "cache_train.npz", train, rebuild), _cached(out / "cache_val.npz", val,
                                                                     rebuild)


def validate(model: DiffusionModel, arr: dict, n: int = 256, batch: int = 128,
             seed: int = 0, temperature: float | None = None) -> dict:
    """Ego/neighbour ADE and ego FDE@8s [m] of 10-step unguided samples on ``n`` val scenes
    (initial-noise ``temperature``; default: the model's sampler setting)."""
    if temperature is not None:
        model = DiffusionModel(model.net, model.schedule,
                               sampler=replace(model.sampler, temperature=temperature))
    idx = np.sort(np.random.default_rng(12345).permutation(len(arr["target"]))[:n])  # mixed sets
    ade, fde, nade = [], [], []
    for i in range(0, len(idx), batch):
        b = md.batch_from(arr, idx[i:i + batch])
        pred = model.sample_tensors(b, seed=seed + i)
        d = torch.linalg.norm(pred[..., 1:, :2] - b["target"][..., 1:, :2], dim=-1)  # [B,K,T]
        m = b["target_mask"][..., 1:].float()
        ade.append(((d[:, 0] * m[:, 0]).sum(1) / m[:, 0].sum(1).clamp(min=1)))
        fde.append(torch.where(m[:, 0, -1] > 0, d[:, 0, -1], torch.nan))
        nade.append((d[:, 1:] * m[:, 1:]).sum((1, 2)) / m[:, 1:].sum((1, 2)).clamp(min=1))
    fde_t = torch.cat(fde)
    return {"ego_ade_m": float(torch.cat(ade).mean()), "ego_fde_m": float(fde_t.nanmean()),
            "nb_ade_m": float(torch.cat(nade).mean())}


def _set_dropout(net: torch.nn.Module, p: float) -> None:
    for m in net.modules():
        if isinstance(m, torch.nn.Dropout):
            m.p = p
        if isinstance(m, torch.nn.MultiheadAttention):
            m.dropout = p


def _lr(base: float, frac: float) -> float:
    """Warm-up (2 %) then cosine decay to 5 % over the time budget fraction ``frac``."""
    if frac < 0.02:
        return base * max(frac / 0.02, 0.05)
    return base * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * min(frac, 1.0))))


LICENCE_NOTE = (
    "Trained on CommonRoad conversions of the highD, SinD and exiD drone datasets. Those datasets "
    "are licensed for non-commercial research use only, and a model trained on them inherits "
    "that restriction: these weights are for non-commercial research use. The code is Apache-2.0.")


def lineage(info: dict) -> list[dict]:
    """The training stages behind a checkpoint, oldest first: each stage's info, following
    ``init_from`` (a checkpoint folder with config.json) back to a run from scratch. A shipped
    checkpoint carries its lineage in ``info["lineage"]``, so the chain survives re-shipping."""
    stages = [info]
    seen = set()
    while stages[0].get("init_from") and "lineage" not in stages[0]:
        src = Path(stages[0]["init_from"])
        cfg = src / "config.json"
        if src in seen or not cfg.is_file():
            stages.insert(0, {"missing": str(src)})
            break
        seen.add(src)
        stages.insert(0, json.loads(cfg.read_text()).get("info", {}))
    if "lineage" in stages[0]:
        stages = list(stages[0]["lineage"]) + stages
    return [{k: v for k, v in st.items() if k != "lineage"} for st in stages]


def ship(run_dir: Path, dest: Path | None = None, temperature: float = 1.0,
         checkpoint: str = "best", notes: Path | None = None) -> Path:
    """Copy ``run_dir/<checkpoint>`` into the package weights folder and write MODEL_CARD.md
    from the checkpoint's recorded info and lineage (no figure is typed by hand); ``notes``
    (markdown) is appended as the card's "Notes" section."""
    dest = dest or WEIGHTS_DIR

    model = DiffusionModel.from_pretrained(run_dir / checkpoint)
    stages = lineage(model.info)  # read before dest (maybe a parent) is overwritten
    model.sampler = SamplerConfig(temperature=temperature)  # current defaults
    model.guidance = GuidanceConfig()
    model.info = dict(model.info, lineage=stages[:-1])
    model.save(dest)
    info = model.info
    hist = json.loads((run_dir / "history.json").read_text()) if (run_dir / "history.json"
                                                                   ).is_file() else []
    size_mb = (dest / "diffusion_model.safetensors").stat().st_size / 1e6
    c = model.net.cfg
    lines = [
        "# Model card: diffusearch joint diffusion model", "",
        "Joint guided diffusion proposal model of DiffuSearch (paper 3.1): ego + 10 nearest "
        "neighbours, 8 s at 10 Hz, ego-centric (x, y, cos h, sin h), DiT with adaLN on diffusion "
        "time, self-attention across agents, cross-attention to agent/lane tokens; VP-SDE, x0 "
        f"prediction; sampled with {model.sampler.solver}, {model.sampler.steps} steps, current "
        f"states pinned, x0 projected on degree-{model.sampler.smooth_degree} polynomials, "
        f"initial-noise temperature {model.sampler.temperature}.", "",
        "## Architecture", "",
        f"- d_model {c.d_model}, heads {c.heads}, encoder layers {c.encoder_layers}, DiT layers "
        f"{c.dit_layers}; {model.net.num_parameters():,} parameters; file {size_mb:.1f} MB "
        "(safetensors: weights + normalisation statistics; config.json alongside).", "",
        "## Data and split", "",
        f"- train scenes: {info.get('train_scenes')} ({info.get('train_datasets')}); "
        f"validation scenes: {info.get('val_scenes')} ({info.get('val_datasets')}).",
        "- Real scenes from `diffusearch.data.load_scenes` (ego = a recorded vehicle, its "
        "recorded future = the target); the train/val split is by whole recording "
        "(`diffusearch.data.split_of`), so no window of a validation recording is trained on. "
        "Synthetic scenes: `diffusearch.synthetic.suite` (train side only).",
        "- Normalisation statistics computed on the training features.", "",
        "## Training", "",
        f"- {info.get('steps')} optimiser steps, {info.get('samples')} samples, batch "
        f"{info.get('batch_size')}, AdamW lr {info.get('lr')} (warm-up + cosine), seed "
        f"{info.get('seed')}, {info.get('train_seconds')} s wall on a 2-core CPU "
        "(`diffusearch train`). Augmentation: small perturbation of the current ego pose with "
        "the first 2 s of the ego target blended back to the record (no future leaks).", "",
        "## Validation (unguided, 10 steps, 256 val scenes, ego frame)", "",
        "| step | seconds | ego ADE [m] | ego FDE@8s [m] | neighbour ADE [m] |", "|---|---|---|---|---|"]
    lines += [f"| {h['step']} | {h['seconds']} | {h['ego_ade_m']:.2f} | {h['ego_fde_m']:.2f} | "
              f"{h['nb_ade_m']:.2f} |" for h in hist]
    what = "the best validation ego ADE" if checkpoint == "best" else f"`{checkpoint}/`"
    lines += ["", f"Shipped checkpoint: {what} of the last stage ({info.get('val', {})}).", ""]
    lines += ["## Training stages (oldest first; each starts from the previous one's weights)", "",
              "| stage | train scenes | steps | samples | lr | seconds | lane-cut aug. | "
              "lane-drop aug. | val ego ADE [m] at the end |", "|---" * 9 + "|"]
    for i, st in enumerate(stages):
        if "missing" in st:
            lines.append(f"| {i + 1} | (checkpoint {st['missing']} not available) ||||||||")
            continue
        lines.append(f"| {i + 1} | {st.get('train_scenes')} | {st.get('steps')} | "
                     f"{st.get('samples')} | {st.get('lr')} | {st.get('train_seconds')} | "
                     f"{st.get('truncate_lanes', 0)} | {st.get('drop_lanes', 0)} | "
                     f"{st.get('val', {}).get('ego_ade_m', float('nan')):.2f} |")
    lines += ["", "Open-loop figures per dataset against baselines: `docs/MODEL.md` "
              "(`diffusearch eval-openloop`).", "", "## Licence", "", LICENCE_NOTE, ""]
    if notes is not None:
        lines += ["## Notes", "", Path(notes).read_text().strip(), ""]
    (dest / "MODEL_CARD.md").write_text("\n".join(lines))
    return dest


def run(args: argparse.Namespace) -> int:
    if args.ship_only:
        dest = ship(args.out, temperature=args.ship_temperature, checkpoint=args.ship_checkpoint,
                    notes=args.card_notes)
        print(f"shipped {dest}")
        return 0

    torch.set_num_threads(int(args.threads))
    torch.manual_seed(args.seed)
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.time()
    train, val = build_data(out, args.seed, args.max_real, args.max_val, args.synthetic,
                            args.rebuild_cache, not args.no_progress, args.stride_s)
    n = len(train["target"])
    if args.init_from is not None:  # architecture and normalisation come with the weights
        net = DiffusionModel.from_pretrained(args.init_from).net
        net.cfg = dataclasses.replace(net.cfg, dropout=args.dropout)
        _set_dropout(net, args.dropout)
    else:
        cfg = ModelConfig(d_model=args.d_model, dit_layers=args.dit_layers,
                          encoder_layers=args.encoder_layers, dropout=args.dropout)
        net = JointModel(cfg)
        net.set_stats(md.compute_stats(train))
    opt = torch.optim.AdamW(net.parameters(), lr=args.lr, weight_decay=1e-4)
    state_file = out / "train_state.pt"
    step, samples, used_s, best = 0, 0, 0.0, float("inf")
    history: list = []
    if args.resume and state_file.is_file():
        prev = DiffusionModel.from_pretrained(out / "last")
        net.load_state_dict(prev.net.state_dict())
        st = torch.load(state_file, weights_only=True)
        opt.load_state_dict(st["opt"])
        step, samples, used_s, best = int(st["step"]), int(st["samples"]), float(st["used_s"]), \
            float(st["best"])
        history = json.loads((out / "history.json").read_text()) if (out / "history.json").is_file() \
            else []
    gen = torch.Generator().manual_seed(args.seed * 1000 + step)
    rng = np.random.default_rng(args.seed * 1000 + step)
    sched = VPSchedule()
    budget = args.minutes * 60.0
    model = DiffusionModel(net, sched)
    info_base = {"train_scenes": int(n), "val_scenes": int(len(val["target"])),
                 "train_datasets": {k: int(v) for k, v in
                                    zip(*np.unique(train["dataset"], return_counts=True))},
                 "val_datasets": {k: int(v) for k, v in
                                  zip(*np.unique(val["dataset"], return_counts=True))},
                 "seed": args.seed, "batch_size": args.batch_size, "lr": args.lr,
                 "stride_s": args.stride_s, "dropout": args.dropout,
                 "truncate_lanes": args.truncate_lanes, "drop_lanes": args.drop_lanes,
                 "init_from": str(args.init_from) if args.init_from else None}
    t0 = time.time() - used_s
    last_val = time.time()
    bar = tqdm(total=int(budget), initial=int(used_s), unit="s", disable=args.no_progress,
               mininterval=10, desc="train")

    def checkpoint(tag: str, metrics: dict | None = None):
        model.info = dict(info_base, steps=step, samples=samples,
                          train_seconds=round(time.time() - t0, 1), val=metrics or {})
        model.save(out / tag)

    while time.time() - t0 < budget:
        net.train()
        for g in opt.param_groups:
            g["lr"] = _lr(args.lr, (time.time() - t0) / budget)
        idx = rng.integers(0, n, args.batch_size)
        batch = md.augment(md.batch_from(train, idx), gen)
        if args.truncate_lanes > 0:
            batch = md.truncate_lanes(batch, gen, args.truncate_lanes)
        if args.drop_lanes > 0:
            batch = md.drop_outer_lane(batch, gen, args.drop_lanes)
        loss, parts = diffusion_loss(net, sched, batch, gen)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), 1.0)
        opt.step()
        step += 1
        samples += args.batch_size
        if step % 20 == 0:
            bar.n = int(time.time() - t0)
            bar.set_postfix(loss=f"{float(loss.detach()):.4f}", ego=f"{parts['ego']:.4f}", step=step)
        done = time.time() - t0 >= budget
        if time.time() - last_val > args.val_every_s or done:
            net.eval()
            met = validate(model, val, seed=args.seed, temperature=args.val_temperature)
            met.update(step=step, samples=samples, loss=float(loss.detach()),
                       seconds=round(time.time() - t0, 1))
            history.append(met)
            bar.write(f"val step {step}: ego ADE {met['ego_ade_m']:.2f} m, FDE "
                      f"{met['ego_fde_m']:.2f} m, nb ADE {met['nb_ade_m']:.2f} m")
            checkpoint("last", met)
            if met["ego_ade_m"] < best:
                best = met["ego_ade_m"]
                checkpoint("best", met)
            torch.save({"opt": opt.state_dict(), "step": step, "samples": samples,
                        "used_s": time.time() - t0, "best": best}, state_file)
            (out / "history.json").write_text(json.dumps(history, indent=1))
            last_val = time.time()
    bar.close()
    rate = samples / max(time.time() - t0, 1e-9)
    print(f"done: {step} steps, {samples} samples ({rate:.0f} samples/s incl. validation), "
          f"best val ego ADE {best:.2f} m, wall {time.time() - t_start:.0f} s -> {out}/best")
    if args.ship:
        dest = ship(out, temperature=args.ship_temperature, checkpoint=args.ship_checkpoint,
                    notes=args.card_notes)
        print(f"shipped {dest}")
    return 0

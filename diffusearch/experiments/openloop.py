"""``diffusearch eval-openloop``: open-loop quality of the joint model on the val recordings.

Per dataset (highD, SinD, exiD) and overall: ego ADE / FDE@8s of the model vs a constant-velocity
(CV) and a constant-speed lane-following (LF) baseline, neighbour ADE vs CV, the share of scenes
whose predicted ego footprint stays inside the drivable area, the ego-vs-neighbour overlap rate,
and guidance on vs off (objective values and ADE/FDE). Writes markdown tables to docs/MODEL.md.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import shapely
import torch

from diffusearch import map_index
from diffusearch import objectives as ob
from diffusearch.geometry import box_corners, box_signed_distance
from diffusearch.model import data as md
from diffusearch.model.diffusion import DiffusionModel, _to_prediction
from diffusearch.provenance import write_section
from diffusearch.scene import features as ft
from diffusearch.types import HORIZON_STEPS, Scene

DATASETS = ("highD", "SinD", "exiD")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--weights", type=Path, default=None, help="model dir (default: shipped)")
    p.add_argument("--max-scenes", type=int, default=300, help="val scenes per dataset")
    p.add_argument("--guided-scenes", type=int, default=40, help="scenes/dataset for guidance")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=Path("docs/MODEL.md"))
    p.add_argument("--json", type=Path, default=None, help="also write the numbers as json")
    p.add_argument("--synthetic", action="store_true", help="evaluate on the synthetic suite")
    p.add_argument("--datasets", default=",".join(DATASETS), help="e.g. exiD (default: all)")
    p.add_argument("--full-map-context", action="store_true",
                   help="ablation: feed every nearby lane and agent, not only the ego's road")
    p.add_argument("--section", default="openloop", help="markdown section written in --out")
    p.add_argument("--temperature", type=float, default=None,
                   help="initial-noise scale (default: the checkpoint's; training checkpoints "
                        "store 1, shipped weights 0)")


# ----------------------------------------------------------------------------- baselines
def constant_velocity(scene: Scene, st: ft.SceneTensors) -> np.ndarray:
    """CV futures of the K predicted slots in the ego frame ``[K, T, 2]`` (from vx, vy)."""
    cur = st.agents[: 1 + ft.PRED_NEIGHBOURS, -1]  # [K, 7]
    t = np.arange(1, HORIZON_STEPS + 1) * scene.dt_s
    return cur[:, None, 0:2] + cur[:, None, 4:6] * t[None, :, None]


def _lane_path(scene: Scene) -> np.ndarray | None:
    """Centre polyline of the ego's current lane and its successors, map frame (None: off-map).

    The current lane is the lane under the ego whose direction best matches the ego heading;
    at a fork the successor on the route is taken (the first successor otherwise). A lane
    change in the recorded future is *not* followed: this is the constant-lane baseline.
    """
    lanes = scene.map.lanes
    s0 = scene.ego_state
    here = map_index.lanes_at(scene.map, s0[:2])
    if not here:
        return None
    on_route = set(scene.route)
    seq = [min(here, key=lambda i: lanes[i].heading_error(s0[:2], s0[2]))]
    while lanes[seq[-1]].successors and len(seq) < 50:
        succ = lanes[seq[-1]].successors
        nxt = next((j for j in succ if j in on_route), succ[0])
        if nxt in seq:
            break
        seq.append(nxt)
    line = np.concatenate([lanes[i].centerline for i in seq]).astype(np.float64)
    keep = np.r_[True, np.hypot(*np.diff(line, axis=0).T) > 1e-6]
    return line[keep] if keep.sum() >= 2 else None


def lane_following(scene: Scene) -> np.ndarray:
    """Ego at constant speed along its current lane's centreline, map frame ``[T, 2]`` (CV if
    the ego is on no lane)."""
    s0 = scene.ego_state
    t = np.arange(1, HORIZON_STEPS + 1) * scene.dt_s
    line = _lane_path(scene)
    if line is None:
        return s0[None, :2] + s0[3] * t[:, None] * np.array([np.cos(s0[2]), np.sin(s0[2])])
    arc = np.r_[0.0, np.cumsum(np.hypot(*np.diff(line, axis=0).T))]
    # project the ego onto the polyline (nearest segment)
    a, b = line[:-1], line[1:]
    ab = b - a
    u = np.clip(((s0[:2] - a) * ab).sum(1) / np.maximum((ab * ab).sum(1), 1e-9), 0, 1)
    q = a + u[:, None] * ab
    k = int(np.argmin(np.hypot(*(q - s0[:2]).T)))
    s_now = arc[k] + u[k] * (arc[k + 1] - arc[k])
    s = s_now + abs(s0[3]) * t
    xy = np.stack([np.interp(s, arc, line[:, 0]), np.interp(s, arc, line[:, 1])], -1)
    over = s > arc[-1]  # past the end: extrapolate along the last segment
    if over.any():
        d = (line[-1] - line[-2]) / max(np.hypot(*(line[-1] - line[-2])), 1e-9)
        xy[over] = line[-1] + (s[over] - arc[-1])[:, None] * d
    return xy


# ----------------------------------------------------------------------------- metrics
def _ade_fde(pred_xy: np.ndarray, gt_xy: np.ndarray, mask: np.ndarray):
    """pred/gt [..., T, 2], mask [..., T] -> (ADE [...], FDE [...] NaN where step T missing)."""
    d = np.hypot(*(pred_xy - gt_xy).transpose(-1, *range(pred_xy.ndim - 1)))
    ade = (d * mask).sum(-1) / np.maximum(mask.sum(-1), 1)
    ade = np.where(mask.sum(-1) > 0, ade, np.nan)
    fde = np.where(mask[..., -1], d[..., -1], np.nan)
    return ade, fde


def footprint_inside(scene: Scene, ego: np.ndarray, tol_m: float = 0.3) -> bool:
    """All 80 predicted ego boxes inside the drivable area (grown by ``tol_m``)."""
    v = scene.vehicle
    boxes = np.concatenate([ego[:, :3], np.broadcast_to([v.length_m, v.width_m],
                                                         (len(ego), 2))], -1)
    polys = shapely.polygons(box_corners(boxes))
    cache = map_index.derived(scene.map)
    key = ("eval.area", tol_m)
    if key not in cache:
        area = scene.map.drivable_area.buffer(tol_m)
        shapely.prepare(area)
        cache[key] = area
    return bool(shapely.covered_by(polys, cache[key]).all())


def ego_overlap(scene: Scene, ego: np.ndarray, agent_boxes: np.ndarray) -> bool:
    """Predicted ego box overlaps any given agent box ``[M, T, 5]`` at the same step."""
    if len(agent_boxes) == 0:
        return False
    v = scene.vehicle
    e = np.concatenate([ego[:, :3], np.broadcast_to([v.length_m, v.width_m], (len(ego), 2))], -1)
    d = box_signed_distance(e[None], agent_boxes)
    return bool((d < 0).any())


def _guided_pair(model: DiffusionModel, scene: Scene, seed: int) -> dict:
    """Objective values and ego errors of one scene, guidance off vs on (same seed)."""
    objs = ob.ObjectiveSet.default()
    off = model.propose(scene, guidance=False, seed=seed)
    ctx = ob.planning_context(scene, off)  # agents: the model's own estimate
    on = model.propose(scene, objectives=objs, guidance=True, seed=seed, context=ctx)
    gt, gv = scene.expert()
    out = {}
    for tag, p in (("off", off), ("on", on)):
        br = ob.breakdown(objs, ctx, p.ego[None])
        for k, v in br.items():
            out[f"{tag}_{k}"] = float(np.asarray(v).ravel()[0])
        a, f = _ade_fde(p.ego[:, :2], gt[:, :2], gv)
        out[f"{tag}_ade"], out[f"{tag}_fde"] = float(a), float(f)
        out[f"{tag}_inside"] = float(footprint_inside(scene, p.ego))
    return out


def evaluate_scenes(model: DiffusionModel, scenes: list, seed: int = 0, guided: int = 40,
                    batch: int = 64) -> dict:
    """All open-loop figures for ``scenes`` grouped by dataset, plus ``overall``."""
    rows = []
    for i in range(0, len(scenes), batch):
        chunk = scenes[i:i + batch]
        sts = [ft.featurize(s) for s in chunk]
        b = ft.as_torch(ft.collate(sts))
        local = model.sample_tensors(b, seed=seed + i)
        for j, (sc, st) in enumerate(zip(chunk, sts)):
            pred = _to_prediction(local[j:j + 1], b["origin"][j:j + 1], st, sc)
            tgt, tm = st.target[:, 1:, :2], st.target_mask[:, 1:]
            m_xy = local[j, :, 1:, :2].numpy()
            cv = constant_velocity(sc, st)
            lf = ft.to_local(np.concatenate([lane_following(sc), np.zeros((HORIZON_STEPS, 1))],
                                            -1), st.origin)[:, :2]
            r = {"dataset": sc.dataset}
            for tag, xy in (("model", m_xy[0]), ("cv", cv[0]), ("lf", lf)):
                a, f = _ade_fde(xy, tgt[0], tm[0])
                r[f"ego_ade_{tag}"], r[f"ego_fde_{tag}"] = float(a), float(f)
            k = st.target_mask[1:, 0]
            if k.any():
                an, _ = _ade_fde(m_xy[1:][k], tgt[1:][k], tm[1:][k])
                ac, _ = _ade_fde(cv[1:][k], tgt[1:][k], tm[1:][k])
                r["nb_ade_model"], r["nb_ade_cv"] = float(np.nanmean(an)), float(np.nanmean(ac))
            r["inside"] = footprint_inside(sc, pred.ego)
            r["overlap_pred"] = ego_overlap(sc, pred.ego, pred.agent_boxes())
            fut = sc.agents_future()
            fb = np.stack([fut.x, fut.y, fut.heading, np.broadcast_to(fut.length[:, None], fut.x.shape),
                           np.broadcast_to(fut.width[:, None], fut.x.shape)], -1)
            fb[..., :2] = np.where(fut.valid[..., None], fb[..., :2], 1e6)  # unobserved: far
            r["overlap_log"] = ego_overlap(sc, pred.ego, fb)
            gt_ego, gv = sc.expert()
            r["inside_expert"] = footprint_inside(sc, gt_ego[gv]) if gv.any() else True
            r["overlap_log_expert"] = ego_overlap(sc, gt_ego[gv], fb[:, gv]) if gv.any() else False
            rows.append(r)
    by = {d: [r for r in rows if r["dataset"] == d] for d in sorted({r["dataset"] for r in rows})}
    # guidance on vs off on a subset per dataset (one scene at a time: own context each)
    gsel: dict[str, list] = {d: [] for d in by}
    for sc in scenes:
        if len(gsel[sc.dataset]) < guided:
            gsel[sc.dataset].append(sc)
    grows = {d: [dict(_guided_pair(model, s, seed), dataset=d) for s in lst]
             for d, lst in gsel.items()}
    out = {d: _summarise(by[d], grows[d]) for d in by}
    out["overall"] = _summarise(rows, [g for lst in grows.values() for g in lst])
    return out


def _summarise(rows: list, grows: list) -> dict:
    def mean(key, src=rows):
        v = np.array([r[key] for r in src if key in r], np.float64)
        return float(np.nanmean(v)) if len(v) and np.isfinite(v).any() else float("nan")

    s: dict[str, float] = {"scenes": len(rows), "guided_scenes": len(grows)}
    for k in ("ego_ade_model", "ego_fde_model", "ego_ade_cv", "ego_fde_cv", "ego_ade_lf",
              "ego_fde_lf", "nb_ade_model", "nb_ade_cv", "inside", "inside_expert",
              "overlap_pred", "overlap_log", "overlap_log_expert"):
        s[k] = mean(k)
    for k in sorted({k for g in grows for k in g if k != "dataset"}):
        s[k] = mean(k, grows)
    if grows:  # where guidance trades one term for another
        up = [g for g in grows if g["on_drivable"] > g["off_drivable"] + 1e-6]
        s["drivable_up"] = float(len(up))
        s["drivable_up_collision_down"] = float(sum(g["on_collision"] < g["off_collision"]
                                                    for g in up))
    return s


def markdown(res: dict, header: str) -> str:
    """Tables of :func:`evaluate_scenes` output."""
    cols = [d for d in (*DATASETS, "synthetic") if d in res] + ["overall"]
    f = lambda v, p=2: "n/a" if v is None or not np.isfinite(v) else f"{v:.{p}f}"
    lines = [header, "", "| figure | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]

    def row(name, key, p=2, scale=1.0):
        lines.append(f"| {name} | " + " | ".join(f(res[c].get(key, np.nan) * scale, p)
                                                 for c in cols) + " |")

    row("val scenes", "scenes", 0)
    for k, n in (("ego_ade", "ego ADE"), ("ego_fde", "ego FDE@8s")):
        row(f"{n} model [m]", f"{k}_model")
        row(f"{n} constant velocity [m]", f"{k}_cv")
        row(f"{n} lane following [m]", f"{k}_lf")
    for c in cols:
        r = res[c]
        for k in ("ego_ade", "ego_fde"):
            for base in ("cv", "lf"):
                ref = r[f"{k}_{base}"]
                r[f"{k}_gain_{base}"] = 1 - r[f"{k}_model"] / ref if ref > 0 else float("nan")
    row("ego ADE reduction vs CV [%]", "ego_ade_gain_cv", 1, 100)
    row("ego FDE reduction vs CV [%]", "ego_fde_gain_cv", 1, 100)
    row("ego ADE reduction vs LF [%]", "ego_ade_gain_lf", 1, 100)
    row("ego FDE reduction vs LF [%]", "ego_fde_gain_lf", 1, 100)
    row("neighbour ADE model [m]", "nb_ade_model")
    row("neighbour ADE constant velocity [m]", "nb_ade_cv")
    row("ego footprint inside drivable area [% scenes]", "inside", 1, 100)
    row("  (recorded expert, same check) [%]", "inside_expert", 1, 100)
    row("ego overlaps predicted neighbour [% scenes]", "overlap_pred", 1, 100)
    row("ego overlaps logged neighbour [% scenes]", "overlap_log", 1, 100)
    row("  (recorded expert, same check) [%]", "overlap_log_expert", 1, 100)
    if not any(res[c].get("guided_scenes", 0) for c in cols):
        return "\n".join(lines) + "\n"
    lines += ["", ("Guidance on vs off (same seed; objective values from `objectives.breakdown`, "
              "context agents = the model's unguided estimate):"), "",
              "| figure | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]
    row("scenes", "guided_scenes", 0)
    terms = sorted({k[4:] for c in cols for k in res[c] if k.startswith("off_")} -
                   {"ade", "fde", "inside"})
    for t in terms + ["ade", "fde"]:
        row(f"{t} off", f"off_{t}", 3)
        row(f"{t} on", f"on_{t}", 3)
    row("ego footprint inside drivable area off [% scenes]", "off_inside", 1, 100)
    row("ego footprint inside drivable area on [% scenes]", "on_inside", 1, 100)
    row("scenes where guidance raises the drivable term", "drivable_up", 0)
    row("  of these, scenes where it lowers the collision term", "drivable_up_collision_down", 0)
    return "\n".join(lines) + "\n"


def run(args: argparse.Namespace) -> int:
    torch.set_num_threads(1)
    model = DiffusionModel.from_pretrained(args.weights)
    if args.temperature is not None:
        model.sampler = replace(model.sampler, temperature=args.temperature)
    ft.EGO_ROAD_ONLY = not args.full_map_context
    t0 = time.time()
    if args.synthetic:
        scenes = md.synthetic_scenes(args.max_scenes, args.seed + 20_000)
    else:
        scenes = []
        for d in [d for d in DATASETS if d in args.datasets.split(",")]:
            scenes += md.real_scenes("val", args.max_scenes, args.seed, datasets=[d])
    if not scenes:
        print("eval-openloop: no val scenes (data loader missing or data dir absent)")
        return 1
    res = evaluate_scenes(model, scenes, args.seed, args.guided_scenes)
    flags = "".join([f" --weights {args.weights}" if args.weights else "",
                     f" --datasets {args.datasets}" if args.datasets != ",".join(DATASETS) else "",
                     " --full-map-context" if args.full_map_context else "",
                     f" --section {args.section}" if args.section != "openloop" else "",
                     f" --temperature {args.temperature:g}" if args.temperature is not None
                     else ""])
    title = "Open-loop evaluation" + (f" ({args.section.replace('_', ' ')})"
                                      if args.section != "openloop" else "")
    hdr = (f"## {title}\n\n`diffusearch eval-openloop --max-scenes {args.max_scenes} "
           f"--guided-scenes {args.guided_scenes}{flags}` on "
           f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}"
           f", 2-core KVM Xeon, 24 GB, no GPU; {time.time() - t0:.0f} s; weights "
           f"{args.weights or 'shipped'}; model sampled unguided ({model.sampler.solver}, "
           f"{model.sampler.steps} steps, smoothing degree {model.sampler.smooth_degree}, "
           f"temperature {model.sampler.temperature:g}), seed "
           f"{args.seed}; guidance {model.guidance}.")
    text = markdown(res, hdr)
    write_section(args.out, args.section, text)
    if args.json:
        args.json.write_text(json.dumps(res, indent=1))
    print(text)
    return 0

"""Where the joint model's ego error comes from: seen vs unseen recordings and locations.

The split is by recording (data README), and for highD it puts the only location-B recording on
the validation side, so every highD val scene is at a location the model never saw (a two-lane
carriageway; the training location A has three lanes a direction). This script measures the same
figures on training-split and validation-split scenes: ego FDE@8s of the model and of constant
velocity, the signed along-track error at 8 s (negative = behind the recorded car, i.e. predicted
too slow), and the share of predictions that beat constant velocity, per dataset and split, and by
the gap to the car ahead on highD. One more row feeds the seen highD scenes with one outer lane
and its vehicles removed (``model.data.drop_outer_lane``): the same traffic on a narrower road.

Usage: ``python benchmarks/model_domain_shift.py [--scenes 300] [--md docs/MODEL.md]``
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from diffusearch.model import DiffusionModel
from diffusearch.model import data as md
from diffusearch.experiments.openloop import constant_velocity
from diffusearch.provenance import machine_line, write_section
from diffusearch.scene import features as ft

GROUPS = (("highD", "train"), ("highD", "val"), ("SinD", "train"), ("SinD", "val"),
          ("exiD", "val"))
GAP_BINS = (("0-30", 0.0, 30.0), ("30-60", 30.0, 60.0), ("over 60", 60.0, np.inf),
            ("none", np.inf, np.inf))  # (name, lo, hi): lo <= gap < hi; "none": no car ahead


def leader_gap(st: ft.SceneTensors, half_lane_m: float = 1.8) -> float:
    """Distance [m] to the nearest agent ahead in the ego's lane (ego frame), inf if none."""
    cur = st.agents[1:, -1]
    ahead = (cur[:, 6] > 0) & (np.abs(cur[:, 1]) < half_lane_m) & (cur[:, 0] > 0)
    return float(cur[ahead, 0].min()) if ahead.any() else float("inf")


def measure(model: DiffusionModel, scenes: list, batch: int = 64, transform=None) -> list[dict]:
    """Per scene: final ego error of model and CV (ego frame, 8 s), lane tokens, leader gap;
    ``transform`` (batch dict -> batch dict) edits the model's input first."""
    rows = []
    for i in range(0, len(scenes), batch):
        chunk = scenes[i:i + batch]
        sts = [ft.featurize(s) for s in chunk]
        b = ft.as_torch(ft.collate(sts))
        if transform is not None:
            b = transform(b)
        local = model.sample_tensors(b, seed=i).numpy()
        for j, (sc, st) in enumerate(zip(chunk, sts)):
            if not st.target_mask[0, -1]:
                continue
            gt = st.target[0, -1, :2]
            rows.append({"model": local[j, 0, -1, :2] - gt,
                         "cv": constant_velocity(sc, st)[0, -1] - gt,
                         "lanes": int(b["lanes_mask"][j].sum()), "gap": leader_gap(st),
                         "recording": sc.name.split("/")[0]})
    return rows


def summary(rows: list[dict]) -> dict:
    m = np.array([r["model"] for r in rows])
    c = np.array([r["cv"] for r in rows])
    fm, fc = np.hypot(*m.T), np.hypot(*c.T)
    return {"n": len(rows), "fde_model": fm.mean(), "fde_cv": fc.mean(),
            "gain": 1 - fm.mean() / fc.mean(), "beats_cv": (fm < fc).mean(),
            "long_model": m[:, 0].mean(), "long_cv": c[:, 0].mean(),
            "lanes": np.mean([r["lanes"] for r in rows]),
            "recordings": len({r["recording"] for r in rows})}


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenes", type=int, default=300, help="scenes per dataset and split")
    ap.add_argument("--weights", default=None)
    ap.add_argument("--md", type=Path, default=None, help="write the section into this markdown")
    a = ap.parse_args()
    torch.set_num_threads(1)
    model = DiffusionModel.from_pretrained(a.weights)
    t0 = time.time()
    res = {}
    for ds, split in tqdm(GROUPS, desc="groups"):
        scenes = md.real_scenes(split, a.scenes, 0, datasets=[ds])
        if scenes:
            res[(ds, split)] = measure(model, scenes)
        if scenes and (ds, split) == ("highD", "train"):  # the seen road, one lane narrower
            gen = torch.Generator().manual_seed(0)
            res[(ds, "train, one outer lane removed")] = measure(
                model, scenes, transform=lambda b, gen=gen: md.drop_outer_lane(b, gen, prob=1.0))
    if not res:
        print("model_domain_shift: no real scenes (../shared/data absent?)")
        return 1
    f = lambda v, p=2: f"{v:.{p}f}"
    lines = ["## Seen vs unseen recordings (`python benchmarks/model_domain_shift.py`)", "",
             (f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, {machine_line()}; "
             f"{time.time() - t0:.0f} s; weights {a.weights or 'shipped'}, "
             f"unguided, seed 0; up to {a.scenes} scenes per row (start every 5 s). Along-track "
             "error: ego-frame x of prediction minus record at 8 s (negative = too slow)."), "",
             ("| dataset | split | recording files | scenes | lane tokens | ego FDE model [m] | "
             "ego FDE CV [m] | reduction vs CV [%] | scenes model beats CV [%] | "
             "along-track error model [m] | along-track error CV [m] |"),
             "|---" * 11 + "|"]
    for (ds, split), rows in res.items():
        s = summary(rows)
        lines.append(f"| {ds} | {split} | {s['recordings']} | {s['n']} | {f(s['lanes'], 1)} | "
                     f"{f(s['fde_model'])} | {f(s['fde_cv'])} | {f(100 * s['gain'], 1)} | "
                     f"{f(100 * s['beats_cv'], 1)} | {f(s['long_model'], 2)} | "
                     f"{f(s['long_cv'], 2)} |")
    lines += ["", "highD by the gap to the car ahead in the ego's lane:", "",
              ("| split | gap [m] | scenes | ego FDE model [m] | ego FDE CV [m] | "
              "along-track error model [m] |"), "|---" * 6 + "|"]
    for split in ("train", "val"):
        rows = res.get(("highD", split), [])
        for name, lo, hi in GAP_BINS:
            sel = [r for r in rows if lo <= r["gap"] < hi or r["gap"] == lo == np.inf]
            if not sel:
                continue
            s = summary(sel)
            lines.append(f"| {split} | {name} | {s['n']} | {f(s['fde_model'])} | "
                         f"{f(s['fde_cv'])} | {f(s['long_model'])} |")
    text = "\n".join(lines) + "\n"
    print(text)
    if a.md:
        write_section(a.md, "domain_shift", text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

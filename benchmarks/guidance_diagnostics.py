"""What objective guidance does to the proposal, step by step, on the decision split's scenes.

For every scene (the start of each closed-loop scenario of ``diffusearch decide``) the shipped
model samples the proposal without and with guidance, for each guidance configuration given. At
every guided denoising step it records, per objective term, the weighted cost and the largest
per-point gradient (metres), and the displacement that guidance applied (largest over the plan
and at 1 s / 2 s ahead). Per configuration the table reports: how often guidance is active (a
term is non-zero), the gradient magnitudes per term, the displacement it applies, the final
plan's lateral shift against the unguided one at 1, 2 and 8 s, and the trade-offs (scenes where
the drivable term rises while the collision term falls, and the final plan's cost per term).

Usage: ``python benchmarks/guidance_diagnostics.py [--per-dataset 20] [--md docs/CLOSED_LOOP.md]``
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as _dt
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from diffusearch import objectives as ob
from diffusearch.model import DiffusionModel
from diffusearch.model import diffusion as dm
from diffusearch.model.guidance import guide_x0, local_to_map_states
from diffusearch.proposals import complete_prediction
from diffusearch.provenance import machine_line, write_section
from diffusearch.scene import features as ft
from diffusearch.experiments.decision import decision_scenes

CONFIGS = {"shipped (peak step)": {}, "peak + cap 2 m/s^2 (closed-loop rows)": {"accel_cap_mps2": 2.0},
           "polyak step": {"step_rule": "polyak"}}


class _Recorder:
    """Wraps ``guide_x0``: records per-term costs and gradients and the applied displacement."""

    def __init__(self):
        self.terms: dict = {}
        self.calls: list[dict] = []

    def __call__(self, x0n, denorm, origin, agent_size, cost, cfg, target_std, smooth=None):
        out = guide_x0(x0n, denorm, origin, agent_size, cost, cfg, target_std, smooth)
        base = denorm(torch.zeros_like(x0n))[:, :1]

        def ego_map(x):
            return local_to_map_states(x[:, :1] * target_std + base, origin)[:, 0]

        with torch.no_grad():
            agents = local_to_map_states(denorm(x0n)[:, 1:], origin)
            t = agents.shape[2]
            boxes = torch.cat([agents[..., :3], agent_size[:, :, None, :].expand(-1, -1, t, 2)], -1)
        rec = {}
        for name, fn in self.terms.items():
            e = ego_map(x0n.detach()).requires_grad_(True)
            with torch.enable_grad():
                c = fn(e, boxes)
                (g,) = torch.autograd.grad(c.sum(), e)
            rec[name] = (float(c.sum()), float(g[..., :2].norm(dim=-1).max()))
        d = (ego_map(out) - ego_map(x0n.detach()))[0, :, :2].norm(dim=-1)
        rec["move"] = (float(d.max()), float(d[9]), float(d[19]))
        self.calls.append(rec)
        return out


def _lateral(ego: np.ndarray, state0: np.ndarray) -> np.ndarray:
    c, s = np.cos(state0[2]), np.sin(state0[2])
    return -(ego[:, 0] - state0[0]) * s + (ego[:, 1] - state0[1]) * c


def measure(model: DiffusionModel, scenes, objs, rec: _Recorder) -> list[dict]:
    """Per scene: the guided-step records and the final plans' lateral shift and costs."""
    out = []
    for sc in tqdm(scenes, desc="scenes", leave=False):
        st = ft.featurize(sc, with_target=False)
        rec.terms = {n: model._cost_fn(sc, st, objs.only(n),
                                       None) for n in objs.names}
        rec.calls = []
        free = complete_prediction(sc, model.propose(sc, objectives=objs, guidance=False))
        guided = complete_prediction(sc, model.propose(sc, objectives=objs, guidance=True))
        ctx = ob.planning_context(sc, guided)
        bf = ob.breakdown(objs, ctx, free.ego[None])
        bg = ob.breakdown(objs, ctx, guided.ego[None])
        dlat = np.abs(_lateral(guided.ego, sc.ego_state) - _lateral(free.ego, sc.ego_state))
        out.append({"calls": rec.calls, "dlat": dlat[[9, 19, 79]],
                    "free": {k: float(v[0]) for k, v in bf.items()},
                    "guided": {k: float(v[0]) for k, v in bg.items()}})
    return out


def table(results: dict[str, list[dict]], names) -> str:
    head = (["config", "guided steps", "active %"]
            + [f"grad {n} (med / p90)" for n in names]
            + ["move max (med / p90) m", "move @1 s p90 m", "lat shift @1/2/8 s (p90) m",
               "drivable up & collision down", "collision free -> guided", "drivable free -> guided"])
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for cfg, res in results.items():
        calls = [c for r in res for c in r["calls"]]
        active = [c for c in calls if any(c[n][0] > 0 for n in names)]
        row = [cfg, str(len(calls)), f"{100 * len(active) / max(len(calls), 1):.0f}"]
        for n in names:
            g = [c[n][1] for c in calls if c[n][0] > 0]
            row.append(f"{np.median(g):.3g} / {np.quantile(g, 0.9):.3g}" if g else "-")
        mv = np.array([c["move"] for c in calls]) if calls else np.zeros((1, 3))
        row += [f"{np.median(mv[:, 0]):.2f} / {np.quantile(mv[:, 0], 0.9):.2f}",
                f"{np.quantile(mv[:, 1], 0.9):.2f}"]
        dl = np.array([r["dlat"] for r in res])
        row.append(" / ".join(f"{np.quantile(dl[:, i], 0.9):.2f}" for i in range(3)))
        trade = sum(r["guided"]["drivable"] > r["free"]["drivable"] + 1e-9
                    and r["guided"]["collision"] < r["free"]["collision"] - 1e-9 for r in res)
        row.append(f"{trade} of {len(res)}")
        for k in ("collision", "drivable"):
            row.append(f"{np.mean([r['free'][k] for r in res]):.3g} -> "
                       f"{np.mean([r['guided'][k] for r in res]):.3g}")
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--per-dataset", type=int, default=20)
    ap.add_argument("--hard", type=int, default=6)
    ap.add_argument("--md", type=Path, default=None, help="write the section into this doc")
    a = ap.parse_args()
    torch.set_num_threads(1)
    started = _dt.datetime.now(_dt.timezone.utc)
    scenes, _ = decision_scenes(None, a.per_dataset, a.hard)
    model = DiffusionModel.from_pretrained()
    objs = ob.ObjectiveSet.default()
    rec = _Recorder()
    dm.guide_x0 = rec  # the model's guidance call goes through the recorder
    shipped = model.guidance
    results = {}
    for name, kw in CONFIGS.items():
        model.guidance = dataclasses.replace(shipped, **kw)
        results[name] = measure(model, scenes, objs, rec)
    text = (f"Command: `python benchmarks/guidance_diagnostics.py --per-dataset {a.per_dataset} "
            f"--hard {a.hard}`  \nDate: {started:%Y-%m-%d %H:%M} UTC  \n"
            f"Machine: {machine_line()}  \n{len(scenes)} scenes (the decision split, at the start "
            f"of each scenario), guidance on the ego row with the paper's four objectives.\n\n"
            + table(results, objs.names))
    print(text)
    if a.md:
        write_section(a.md, "guidance_diagnostics", text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

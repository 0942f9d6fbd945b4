"""Diagnose each referee disagreement of a benchmark run (needs ``--save-rollouts``).

For every (rollout, question) where our metrics and commonroad-drivability-checker differ
(:func:`diffusearch.experiments.agreement.disagreements`) it prints the facts that usually explain it and
renders a PNG at the disputed step:

- collision: per agent, the smallest exact signed distance to the ego (SAT, our geometry) over the
  rollout, at which step, whether the boxes already overlap at step 0, the agent type, and
  whether the agent is valid at that step;
- off road: our largest corner distance outside the lanes / drivable area (DAC tolerance 0.3 m)
  and the referee's first step not enclosed.

    nice python benchmarks/referee_disagreements.py out/peers_val --png out/peers_val/disagree
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def _collision_facts(ro, step: int | None) -> list[str]:
    from diffusearch.geometry import box_signed_distance
    from diffusearch.types import AgentType

    v = ro.vehicle
    t = ro.ego.shape[0]
    ego = np.c_[ro.ego[:, :3], np.full(t, v.length_m), np.full(t, v.width_m)]
    boxes = ro.agents.boxes()[:, :t]
    valid = ro.agents.valid[:, :t].astype(bool)
    d = np.where(valid, box_signed_distance(ego[None], boxes), np.inf)  # [N, T]
    out = []
    for n in np.argsort(d.min(1))[:2]:
        k = int(np.argmin(d[n]))
        out.append(f"agent {int(ro.agents.ids[n])} ({AgentType(int(ro.agents.agent_type[n])).name}, "
                   f"{ro.agents.length[n]:.2f} x {ro.agents.width[n]:.2f} m): min signed distance "
                   f"{d[n, k]:+.3f} m at step {k}; at step 0 {d[n, 0]:+.3f} m"
                   + (f"; at step {step}: {d[n, step]:+.3f} m" if step is not None and step >= 0 else ""))
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", help="benchmark output folder")
    ap.add_argument("--png", default=None, help="folder for one PNG per disagreement")
    args = ap.parse_args()

    from diffusearch.sim import load_rollout
    from diffusearch.experiments.agreement import disagreements
    from diffusearch.experiments.store import ResultStore, rollout_path

    root = Path(args.out)
    rows = ResultStore(root / "results.jsonl").latest()
    dis = disagreements(rows)
    print(f"{len(dis)} disagreements")
    for i, d in enumerate(dis):
        path = rollout_path(root / "rollouts", d["key"])
        ro = load_rollout(path)
        row = next(r for r in rows if r["key"] == d["key"])
        print(f"\n[{i}] {d['key']} {d['question']}: ours {d['ours']} (step {d['ours_step']}), "
              f"referee {d['referee']} (step {d['referee_step']})")
        if d["question"].startswith("collision"):
            step = d["referee_step"] if d["referee"] else d["ours_step"]
            for line in _collision_facts(ro, step):
                print("   ", line)
            print("    our collision records:", json.dumps(row["ours"]["collisions"])[:400])
            frame = step
        else:
            o = row["ours"]
            print(f"    ours: DAC {o['drivable_area_compliance']}, max corner distance outside "
                  f"{o['max_dac_violation_m']:.3f} m, first violation step {o['first_dac_violation_step']}")
            frame = d["referee_step"] if d["referee"] else o["first_dac_violation_step"]
        if args.png and frame is not None and frame >= 0:
            from diffusearch.experiments.render import draw_frame

            Path(args.png).mkdir(parents=True, exist_ok=True)
            png = Path(args.png) / f"{i:02d}.png"
            draw_frame(ro, int(frame), radius_m=25.0).save(png)
            print(f"    png: {png} (step {frame})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

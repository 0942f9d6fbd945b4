"""Sanity figure: CLS of the *recorded* expert (no tracker) on real val scenes, per dataset.

    python benchmarks/metrics_expert_real.py [--scenes 30] [--markdown docs/METRICS.md]

The recorded future is scored as if it had been driven (rollout = log), so every deviation
from 100 is a property of the data or of the lanelet mapping, not of a planner.
"""

from __future__ import annotations

import argparse
import subprocess

import numpy as np

from diffusearch.data import load_scenes
from diffusearch.metrics import BREAKDOWN, aggregate, run_metrics, to_markdown
from diffusearch.types import Rollout


def log_rollout(sc, steps: int = 150) -> Rollout:
    """The scene's recorded ego future (up to 15 s) as a rollout, agents log-replayed."""
    w = sc.ego.window(sc.current, sc.current + steps)
    n = int(np.argmin(w.valid[0])) if not w.valid[0].all() else steps
    ego = w.states()[0][:n]
    return Rollout(scene_name=sc.name, dataset=sc.dataset, map=sc.map, vehicle=sc.vehicle,
                   ego=ego, ego_accel=np.gradient(ego[:, 3], sc.dt_s), ego_steer=np.zeros(n),
                   agents=sc.agents.window(sc.current, sc.current + n), expert=ego,
                   expert_valid=np.ones(n, bool), route=sc.route, dt_s=sc.dt_s)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenes", type=int, default=30)
    ap.add_argument("--markdown", default=None)
    args = ap.parse_args()
    rows = []
    for ds in ("highD", "SinD", "exiD"):
        for sc in load_scenes(split="val", datasets=[ds], max_scenes=args.scenes):
            try:
                rows.append({"dataset": ds, **run_metrics(log_rollout(sc))})
            except Exception as e:  # noqa: BLE001 - counted as failed
                rows.append({"dataset": ds, "error": f"{type(e).__name__}: {e}"})
    table = aggregate(rows, by=("dataset",))
    md = to_markdown(table, by=("dataset",), digits=1)
    print(md)
    if args.markdown:
        from metrics_speed import _write_between  # noqa: E402 - sibling script

        date = subprocess.run(["date", "-u"], capture_output=True, text=True).stdout.strip()
        text = (f"Command: `python benchmarks/metrics_expert_real.py --scenes {args.scenes} --markdown "
                f"{args.markdown}`; date: {date}; machine: 2-core KVM Xeon, 24 GB, no GPU. Recorded expert, "
                f"val split, first {args.scenes} scenes per dataset, 100 x means (columns: "
                + ", ".join(f"{k} = {v}" for k, v in BREAKDOWN.items()) + ").\n\n" + md)
        _write_between(args.markdown, text, "expert")


if __name__ == "__main__":
    main()

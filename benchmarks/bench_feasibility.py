"""Offline KS-model feasibility (commonroad-drivability-checker) of planner outputs.

Reads the rollouts a benchmark run saved (``diffusearch benchmark ... --save-rollouts``), takes a
few per planner and checks with :func:`diffusearch.peers.referee.kinematic_feasibility`

- ``executed``: the first ``--steps`` executed ego states after the start state,
- ``plan@0``: the planner's first plan (``Rollout.plans[0]``, its first ``--steps`` states).

Prints, per planner and kind, the feasible share, the median feasible transitions and the median
time per trajectory; ``--md`` writes a markdown fragment.

    nice python benchmarks/bench_feasibility.py out/peers_val --per-planner 4 --md out/feas.md
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections import defaultdict
from pathlib import Path


def _rollouts(root: Path, per_planner: int, agents: str | None) -> dict[str, list[Path]]:
    by = defaultdict(list)
    for p in sorted((root / "rollouts").rglob("*.npz")):
        planner, mode = p.relative_to(root / "rollouts").parts[0].split("__")[:2]
        if agents and mode != agents:
            continue
        if len(by[planner]) < per_planner:
            by[planner].append(p)
    return dict(by)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", help="benchmark output folder (with rollouts/)")
    ap.add_argument("--per-planner", type=int, default=4)
    ap.add_argument("--steps", type=int, default=80, help="states per checked trajectory")
    ap.add_argument("--agents", default="log", help="agent mode of the rollouts (log | idm | '')")
    ap.add_argument("--md", default=None)
    args = ap.parse_args()

    from diffusearch.peers.referee import kinematic_feasibility
    from diffusearch.sim import load_rollout

    sets = _rollouts(Path(args.out), args.per_planner, args.agents or None)
    if not sets:
        raise SystemExit(f"{args.out}/rollouts: no saved rollouts "
                         "(run the benchmark with --save-rollouts)")
    header = ("| planner | trajectory | feasible | share % | median feasible transitions "
              "| median s / trajectory |")
    lines = [header, "|---|---|---|---|---|---|"]
    for planner, paths in sets.items():
        res = defaultdict(list)
        for p in paths:
            ro = load_rollout(p)
            trajs = {"executed": ro.ego[1: 1 + args.steps]}
            if ro.plans is not None:
                trajs["plan@0"] = ro.plans[0][: args.steps]
            for kind, traj in trajs.items():
                t0 = time.perf_counter()
                ok, n = kinematic_feasibility(traj, ro.ego[0], ro.vehicle, ro.dt_s)
                res[kind].append((ok, n, time.perf_counter() - t0))
        for kind, r in res.items():
            ok = sum(x[0] for x in r)
            line = (f"| {planner} | {kind} | {ok}/{len(r)} | {100.0 * ok / len(r):.0f} | "
                    f"{statistics.median(x[1] for x in r):.0f} | "
                    f"{statistics.median(x[2] for x in r):.3f} |")
            lines.append(line)
            print(line, flush=True)
    text = "\n".join(lines) + "\n"
    print(text)
    if args.md:
        Path(args.md).write_text(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

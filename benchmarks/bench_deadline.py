"""Does ``Budget.deadline_s`` bound the whole ``Planner.plan()``, also under CPU load?

For each deadline, the default planner (guided diffusion proposal + MCTS, the shipped weights)
plans every synthetic scene once to warm the per-map work (ESDF grid, lane index: not
interruptible, paid once per map), then ``--repeats`` more times; the table gives the wall time
of ``plan()`` (median / p90 / max), the largest overrun past the deadline, the share of cycles
within the deadline + ``--margin-ms``, and the median number of MCTS simulations done.
``--busy N`` starts N spinning processes beside it for the run (CPU load).

    MALLOC_MMAP_THRESHOLD_=1000000000 python benchmarks/bench_deadline.py --busy 2 \
        --markdown docs/MCTS.md --section deadline
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import sys
import time
from pathlib import Path

import numpy as np

from diffusearch.planner import EMERGENCY_RESERVE_S, Planner
from diffusearch.provenance import code_version, machine_line, write_section
from diffusearch.synthetic import suite
from diffusearch.types import Budget


def _spin(stop) -> None:
    while not stop.is_set():
        sum(i * i for i in range(10_000))


def measure(deadline_s: float, scenes, repeats: int, margin_s: float) -> dict:
    planner = Planner.from_pretrained(budget=Budget(simulations=None, deadline_s=deadline_s))
    walls, sims = [], []
    for scene in scenes:
        planner.plan(scene)  # per-map work and first-call costs
        for _ in range(repeats):
            t = time.perf_counter()
            plan = planner.plan(scene)
            walls.append(time.perf_counter() - t)
            sims.append(plan.refinement.extras.get("simulations", 0))
    w = np.asarray(walls)
    return {"deadline_s": deadline_s, "n": len(w), "median": np.median(w),
            "p90": np.percentile(w, 90), "max": w.max(), "overrun": max(0.0, w.max() - deadline_s),
            "within": float(np.mean(w <= deadline_s + margin_s)),
            "sims": float(np.median(sims))}


def markdown(rows: list[dict], cmd: str, busy: int, load: float, margin_ms: float) -> str:
    rev = code_version()
    lines = [f"Command: `{cmd}`  ",
             (f"Date: {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; commit {rev}; "
             f"machine: {machine_line()}; {busy} spinning processes "
             f"beside it, load average {load:.1f} at the end"), "",
             (f"| deadline [ms] | cycles | wall median / p90 / max [ms] | largest overrun [ms] | "
             f"within deadline + {margin_ms:.0f} ms | MCTS simulations (median) |"),
             "|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {1e3 * r['deadline_s']:.0f} | {r['n']} | {1e3 * r['median']:.0f} / "
                     f"{1e3 * r['p90']:.0f} / {1e3 * r['max']:.0f} | {1e3 * r['overrun']:.0f} | "
                     f"{100 * r['within']:.0f} % | {r['sims']:.0f} |")
    return "\n".join(lines) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--deadlines", default="0.05,0.1,0.2", help="seconds, comma-separated")
    ap.add_argument("--scenes", type=int, default=4, help="synthetic scenes")
    ap.add_argument("--repeats", type=int, default=5, help="timed plans per scene")
    ap.add_argument("--busy", type=int, default=0, help="spinning processes beside the run")
    ap.add_argument("--margin-ms", type=float, default=1e3 * (EMERGENCY_RESERVE_S + 0.02))
    ap.add_argument("--markdown", default=None, help="write the table into this doc")
    ap.add_argument("--section", default="deadline")
    args = ap.parse_args()
    scenes = suite(args.scenes, seed=0)
    stop = mp.Event()
    spinners = [mp.Process(target=_spin, args=(stop,), daemon=True) for _ in range(args.busy)]
    for p in spinners:
        p.start()
    try:
        rows = [measure(float(d), scenes, args.repeats, 1e-3 * args.margin_ms)
                for d in args.deadlines.split(",")]
        load = os.getloadavg()[0]
    finally:
        stop.set()
        for p in spinners:
            p.join(timeout=5)
    md = markdown(rows, "python " + " ".join(sys.argv[0:1] + sys.argv[1:]), args.busy, load,
                  args.margin_ms)
    print(md)
    if args.markdown:
        write_section(Path(args.markdown), args.section, md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

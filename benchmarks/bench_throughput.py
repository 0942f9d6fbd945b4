"""Closed-loop throughput: simulations per minute with 1 and with N worker processes on the same
jobs (the first scenes of the decision split), and their ratio.

    MALLOC_MMAP_THRESHOLD_=1000000000 MALLOC_TRIM_THRESHOLD_=1000000000 \
    MALLOC_TOP_PAD_=100000000 python benchmarks/bench_throughput.py \
        --planners pdm_closed,diffusearch --scenes 4 --duration 8 --md docs/SPEED.md

Each worker count runs the same jobs into a fresh store (nothing is resumed); the order of the
worker counts alternates over ``--repeats`` so that neither always runs first.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from diffusearch.provenance import code_version, machine_line, write_section
from diffusearch.experiments.benchmark import run_on_scenes
from diffusearch.experiments.decision import decision_scenes


def measure(planners: str, agents: str, n_scenes: int, duration_s: float,
            workers: list[int], repeats: int) -> dict[int, list[float]]:
    """Simulations per minute of every worker count, ``repeats`` times each."""
    scenes = decision_scenes()[0][:n_scenes]
    rates: dict[int, list[float]] = {w: [] for w in workers}
    for rep in range(repeats):
        for w in (workers if rep % 2 == 0 else workers[::-1]):
            with tempfile.TemporaryDirectory() as tmp:
                _, _, rows, stats = run_on_scenes(scenes, planners, agents, Path(tmp),
                                                  workers=str(w), duration_s=duration_s,
                                                  referee=False, progress=False)
            errors = sum(r["error"] is not None for r in rows)
            if errors:
                raise SystemExit(f"{errors} simulations failed with {w} workers")
            rates[w].append(float(stats["sims_per_min"]))
            print(f"workers {w}: {stats['done']} simulations in {stats['wall_s']:.1f} s = "
                  f"{rates[w][-1]:.2f} sims/min", flush=True)
    return rates


def markdown(rates: dict[int, list[float]], cmd: str, planners: str, agents: str,
             n_scenes: int, duration_s: float) -> str:
    base = min(rates)
    jobs = n_scenes * len(planners.split(",")) * len(agents.split(","))
    lines = [f"Command: `{cmd}`  ",
             f"Date: {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; commit "
             f"{code_version()}; machine: {machine_line()}  ",
             f"{jobs} simulations per run ({n_scenes} decision scenes x rows {planners} x agents "
             f"{agents}, {duration_s:g} s each), {len(rates[base])} runs per worker count.", "",
             f"| workers | sims/min (median) | runs | speed-up over {base} worker |",
             "|---|---|---|---|"]
    for w, r in rates.items():
        lines.append(f"| {w} | {np.median(r):.2f} | {len(r)} | "
                     f"{np.median(r) / np.median(rates[base]):.2f} |")
    return "\n".join(lines) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--planners", default="pdm_closed,diffusearch")
    ap.add_argument("--agents", default="log")
    ap.add_argument("--scenes", type=int, default=4, help="first N scenes of the decision split")
    ap.add_argument("--duration", type=float, default=8.0, help="seconds per simulation")
    ap.add_argument("--workers", default="1,2", help="worker counts to compare")
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--md", default=None, help="write the table as section 'throughput' here")
    args = ap.parse_args()
    workers = [int(w) for w in args.workers.split(",")]
    rates = measure(args.planners, args.agents, args.scenes, args.duration, workers, args.repeats)
    md = markdown(rates, "python " + " ".join(sys.argv), args.planners, args.agents, args.scenes,
                  args.duration)
    print(md)
    if args.md:
        write_section(Path(args.md), "throughput", md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Where a closed-loop planning cycle spends its time: a py-spy sampling profile of short
closed-loop runs, split into proposal, context (with the route priors), search tree, rollouts,
reward, emergency brake and the simulator's own work, in ms per closed-loop step.

    MALLOC_MMAP_THRESHOLD_=1000000000 MALLOC_TRIM_THRESHOLD_=1000000000 \
    MALLOC_TOP_PAD_=100000000 python benchmarks/profile_cycle.py --planners diffusearch \
        --scenes 4 --duration 6 --md docs/SPEED.md --section profile_split

Needs py-spy (``pip install py-spy``). Every scene is planned once before its simulation, so
the per-map work of a scene's first cycle (ESDF tiles, lane index) is not in the split; only
samples inside the simulations count.
"""

from __future__ import annotations

import argparse
import collections
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from diffusearch.provenance import code_version, machine_line, write_section

# (category, frame marker): the first marker found in a sample's stack, in this order, names
# its category; markers are "function (file" prefixes of py-spy's frame names
CATEGORIES = (
    ("proposal", "DiffusionModel.propose (diffusearch/model/diffusion.py"),
    ("route priors", "Planner._best_route (diffusearch/planner.py"),
    ("context", "planning_context (diffusearch/objectives/context.py"),
    ("reward", "_Search.score (diffusearch/refiners/mcts/search.py"),
    ("rollouts", "_Search.rollout_paths (diffusearch/refiners/mcts/search.py"),
    ("search tree", "search (diffusearch/refiners/mcts/search.py"),
    ("emergency brake", "emergency_brake (diffusearch/refiners/base.py"),
    ("candidate scoring", "score_candidates (diffusearch/scoring/"),  # PDM-Closed's stages
    ("IDM proposals", "idm_rollout (diffusearch/baselines/idm_planner.py"),
    ("tracking proposals", "track (diffusearch/tracker.py"),
)
PLAN_MARKER = ".plan (diffusearch/"  # Planner.plan, PDMClosedPlanner.plan, IDMPlanner.plan, ...
SIM_MARKER = "_simulate (diffusearch/sim/simulator.py"


def worker(planners: list[str], n_scenes: int, duration_s: float, out: Path) -> None:
    """Simulate every row on the first scenes (planned once first) and write the step counts."""
    import torch

    from diffusearch.experiments.decision import decision_scenes
    from diffusearch.rows import make_planner
    from diffusearch.sim.simulator import simulate

    torch.set_num_threads(1)
    scenes = decision_scenes()[0][:n_scenes]
    steps = {}
    for name in planners:
        planner = make_planner(name)
        n = 0
        for s in scenes:
            planner.plan(s)  # per-map work outside the profiled simulations
            ro = simulate(s, planner, agents="log", duration_s=duration_s,
                          min_duration_s=min(duration_s, 8.0), planner_name=name)
            n += len(ro.info["planner_runtime_s"])
        steps[name] = n
    out.write_text(json.dumps({"steps": steps, "scenes": [s.name for s in scenes],
                               "code": code_version()}))


def split(raw: Path, rate_hz: int) -> dict[str, float]:
    """Seconds per category from py-spy's raw output of one :func:`worker` run."""
    out: dict[str, float] = collections.Counter()
    for line in raw.read_text().splitlines():
        stack, _, count = line.rpartition(" ")
        if SIM_MARKER not in stack:
            continue
        if PLAN_MARKER not in stack:
            cat = "simulator (agents, tracker)"
        else:
            cat = next((c for c, m in CATEGORIES if m in stack), "plan, other")
        out[cat] += int(count) / rate_hz
    return out


def markdown(results: dict[str, tuple[dict[str, float], int]], cmd: str, scenes: list[str],
             rate: int, code: str) -> str:
    """``results``: row -> (seconds per category, closed-loop steps)."""
    lines = [f"Command: `{cmd}`  ",
             (f"Date: {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; commit "
              f"{code}; machine: {machine_line()}; py-spy at {rate} Hz  "),
             (f"{len(scenes)} decision scenes, log-replay agents; ms per closed-loop step "
              "(samples / rate / steps)."), "",
             "| planner | stage | ms per step | share |", "|---|---|---|---|"]
    for row, (cats, n) in results.items():
        tot = sum(cats.values())
        for cat, sec in sorted(cats.items(), key=lambda kv: -kv[1]):
            lines.append(f"| {row} | {cat} | {1e3 * sec / n:.1f} | {100 * sec / tot:.0f} % |")
        lines.append(f"| {row} | **all ({n} steps)** | **{1e3 * tot / n:.1f}** | 100 % |")
    return "\n".join(lines) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--planners", default="pdm_closed,diffusearch",
                    help="rows, each profiled in its own py-spy run")
    ap.add_argument("--scenes", type=int, default=4)
    ap.add_argument("--duration", type=float, default=6.0)
    ap.add_argument("--rate", type=int, default=200, help="py-spy samples per second")
    ap.add_argument("--md", default=None)
    ap.add_argument("--section", default="profile_split")
    ap.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    planners = args.planners.split(",")
    if args.worker:
        worker(planners, args.scenes, args.duration, Path(args.worker))
        return 0
    if shutil.which("py-spy") is None:
        raise SystemExit("profile_cycle: py-spy is not installed (pip install py-spy)")
    results, scenes, code = {}, [], ""
    for row in planners:  # one py-spy run per row
        with tempfile.TemporaryDirectory() as tmp:
            raw, meta = Path(tmp) / "profile.raw", Path(tmp) / "steps.json"
            subprocess.run(["py-spy", "record", "-r", str(args.rate), "-f", "raw", "-o",
                            str(raw), "--", sys.executable, __file__, "--planners", row,
                            "--scenes", str(args.scenes), "--duration", str(args.duration),
                            "--worker", str(meta)], check=True)
            info = json.loads(meta.read_text())
            results[row] = (split(raw, args.rate), max(1, info["steps"][row]))
            scenes, code = info["scenes"], info["code"]
    md = markdown(results, "python " + " ".join(sys.argv), scenes, args.rate, code)
    print(md)
    if args.md:
        write_section(Path(args.md), args.section, md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

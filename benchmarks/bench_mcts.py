"""Speed of the MCTS refiner (issue #6): 256 simulations, 8 s horizon, 16 agents.

Measures (medians of repeated runs, wall clock and process CPU time):
  * ``refine`` with 256 simulations (search + emergency check) and its share in the reward;
  * the floor: scoring the same number of full trajectories in ONE batch with the same reward;
  * runtime for budgets 32..1024; selections per reward call (virtual visits) 1..32;
  * the search without a reward (tree bookkeeping + bicycle rollouts);
  * the whole ``Planner.plan`` cycle (model proposal when a checkpoint exists).

Usage::

    MALLOC_MMAP_THRESHOLD_=1000000000 MALLOC_TRIM_THRESHOLD_=1000000000 \\
    MALLOC_TOP_PAD_=100000000 python benchmarks/bench_mcts.py --md docs/MCTS.md

``--md`` replaces the block between ``<!-- bench:start -->`` and ``<!-- bench:end -->``.
"""

from __future__ import annotations

import argparse
import dataclasses
import platform
import time
from pathlib import Path

import numpy as np

from diffusearch.provenance import code_version, machine_line, write_section


def _timed(fn, repeats: int):
    """Median wall and CPU seconds of ``fn()`` over ``repeats`` runs, and the last result."""
    wall, cpu, out = [], [], None
    for _ in range(repeats):
        w, c = time.perf_counter(), time.process_time()
        out = fn()
        wall.append(time.perf_counter() - w)
        cpu.append(time.process_time() - c)
    return float(np.median(wall)), float(np.median(cpu)), out


def _case(num_agents: int, esdf_resolution_m: float):
    """stopped_vehicle seed 5 (16 agents now): CV ego (collides) + recorded futures of the
    ``num_agents`` nearest agents."""
    from diffusearch import objectives
    from diffusearch.proposals import constant_velocity_prediction, expert_prediction
    from diffusearch.synthetic import make_scenario

    scene = make_scenario("stopped_vehicle", 5)
    ex = expert_prediction(scene)
    d = np.linalg.norm(ex.agents[:, 0, :2] - scene.ego_state[:2], axis=1)
    keep = np.sort(np.argsort(d)[:num_agents])
    pred = dataclasses.replace(
        ex, ego=constant_velocity_prediction(scene).ego, agents=ex.agents[keep],
        agent_ids=ex.agent_ids[keep], agent_size=ex.agent_size[keep],
        agent_type=ex.agent_type[keep], agent_valid=ex.agent_valid[keep], source="cv+recorded")
    ctx = objectives.planning_context(scene, pred, esdf_resolution_m=esdf_resolution_m)
    return scene, pred, ctx


def _row(name: str, wall: float, cpu: float, note: str = "") -> str:
    return f"| {name} | {wall * 1e3:.1f} | {cpu * 1e3:.1f} | {note} |"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--agents", type=int, default=16)
    ap.add_argument("--compile", type=int, choices=(0, 1), default=1,
                    help="torch.compile the MCTS reward (warm-up excluded from the timings)")
    ap.add_argument("--md", type=Path, default=None, help="markdown file to update")
    args = ap.parse_args(argv)

    import torch

    torch.set_num_threads(1)
    from diffusearch import objectives
    from diffusearch.refiners import get_refiner
    from diffusearch.refiners.mcts.actions import rollout_cumsum
    from diffusearch.types import Budget

    scene, pred, ctx = _case(args.agents, 0.25)
    objs = objectives.ObjectiveSet.default()
    compile_ = bool(args.compile)
    reward = objectives.mcts_reward(objs, ctx, compile=compile_)
    mk = lambda **kw: get_refiner("mcts", compile_reward=compile_, **kw)  # noqa: E731
    refiner = mk()
    refine = lambda r, b: r.refine(pred, ctx, objs, b)  # noqa: E731
    t0 = time.perf_counter()
    for _ in range(2):  # warm-up: compile / caches at every batch size the search uses
        refine(refiner, Budget(simulations=256))
    warm_s = time.perf_counter() - t0
    n = args.repeats
    rows = []

    # 1. MCTS 256 and its reward share
    w256, c256, out = _timed(lambda: refine(refiner, Budget(simulations=256)), n)
    info = out.extras
    shares = []
    for _ in range(n):
        i = refine(refiner, Budget(simulations=256))
        shares.append(i.extras["reward_time_s"] / i.time_s)
    rows.append(_row("MCTS 256 simulations (`refine`)", w256, c256,
                     f"{info['trajectories']} trajectories in {info['reward_calls']} reward calls; "
                     f"reward share {np.median(shares):.0%}"))

    # 2. floor: the same number of full trajectories in one batch
    rng = np.random.default_rng(0)
    acts = np.stack([rng.normal(0.0, 2.0, (info["trajectories"], 80)),
                     rng.normal(0.0, 0.02, (info["trajectories"], 80))], -1)
    batch = rollout_cumsum(ctx.ego_state0, acts, ctx.vehicle)
    reward(batch)
    wf, cf, _ = _timed(lambda: reward(batch), n)
    rows.append(_row(f"floor: {info['trajectories']} trajectories, one reward call", wf, cf,
                     f"MCTS / floor = {w256 / wf:.2f} (wall), {c256 / cf:.2f} (CPU)"))

    # 3. search cost without the reward (tree + rollouts)
    zero = lambda e: np.zeros(e.shape[0])  # noqa: E731
    ws, cs, res = _timed(lambda: refiner.search(ctx.ego_state0, pred.ego, zero, ctx.vehicle,
                                                 Budget(simulations=256), ctx.dt_s,
                                                 time.perf_counter()), n)
    rows.append(_row("search 256 with a free reward (tree + bicycle rollouts)", ws, cs,
                     f"{res.trajectories} trajectories"))

    # 4. budgets
    for sims in (32, 64, 128, 256, 512, 1024):
        w, c, o = _timed(lambda: refine(refiner, Budget(simulations=sims)), max(3, n // 2))
        rows.append(_row(f"budget {sims}", w, c, f"{o.extras['trajectories']} trajectories, "
                         f"{w / sims * 1e3:.2f} ms per simulation"))

    # 5. selections per reward call (virtual visits)
    for k in (1, 4, 8, 16, 32):
        r = mk(selections_per_batch=k)
        refine(r, Budget(simulations=256))
        w, c, o = _timed(lambda: refine(r, Budget(simulations=256)), max(3, n // 2))
        rows.append(_row(f"256 simulations, {k} selections per reward call", w, c,
                         f"{o.extras['reward_calls']} reward calls, reward {o.reward:.2f}"))

    # 6. whole planning cycle
    from diffusearch.planner import Planner

    cfg = {"compile_reward": compile_}
    try:
        planner, label = Planner.from_pretrained(refiner_config=cfg), "model (guided diffusion)"
    except FileNotFoundError:  # no checkpoint yet: same network and cost, random weights
        from diffusearch.model import DiffusionModel

        planner = Planner(proposal="model", model=DiffusionModel(), refiner_config=cfg)
        label = "model (guided diffusion, RANDOM weights: no checkpoint yet)"
    except RuntimeError as e:
        planner, label = None, f"model unavailable: {e}"
    cycles = [("constant_velocity", Planner(proposal="constant_velocity", refiner_config=cfg))]
    if planner is not None:
        cycles.insert(0, (label, planner))
    for name, pl in cycles:
        pl.plan(scene)
        w, c, p = _timed(lambda: pl.plan(scene), n)
        stages = ", ".join(f"{k} {v * 1e3:.1f}" for k, v in p.timings_s.items())
        rows.append(_row(f"`Planner.plan` cycle, proposal={name}", w, c, f"last run ms: {stages}"))
    if planner is None:
        rows.append(f"| `Planner.plan` with the model | - | - | {label} |")

    head = [f"Command: `python benchmarks/bench_mcts.py --repeats {n} --compile {args.compile}`",
            f"Date: {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; commit {code_version()}; "
            f"machine: {machine_line()}; python {platform.python_version()}, "
            f"torch {torch.__version__}, "
            f"1 torch thread; load average at start {_load()}",
            f"Scene: synthetic stopped_vehicle seed 5, {ctx.agent_boxes.shape[0]} agents x "
            f"{ctx.agent_boxes.shape[1]} steps, CV ego proposal; reward = "
            f"`objectives.mcts_reward(ObjectiveSet.default())` "
            f"({'torch.compile' if compile_ else 'eager'}; warm-up {warm_s:.1f} s excluded).", "",
            "| what | median wall [ms] | median CPU [ms] | notes |", "|---|---|---|---|"]
    text = "\n".join(head + rows)
    print(text)
    if args.md is not None:
        write_section(args.md, "bench", text, opening="start")
    return 0


def _load() -> str:
    try:
        return Path("/proc/loadavg").read_text().split()[0]
    except OSError:
        return "?"


if __name__ == "__main__":
    raise SystemExit(main())

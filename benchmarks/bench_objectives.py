"""Speed of the objective evaluators against the floor of a bare vectorised SAT distance.

    MALLOC_MMAP_THRESHOLD_=1000000000 MALLOC_TRIM_THRESHOLD_=1000000000 \
    MALLOC_TOP_PAD_=100000000 nice python benchmarks/bench_objectives.py --write docs/OBJECTIVES.md

Measures (medians; evaluator and its floor are timed alternately so that load on a shared
machine hits both alike):
* MCTS side: ``mcts_reward`` (all four terms) on B candidate trajectories x 80 steps vs 16 agents,
  eager and ``torch.compile``d, for B in --batches; floor = ``geometry.box_signed_distance_torch``
  on all B x 16 x 80 box pairs (eager and compiled) and its numpy twin, plus the closed-form
  signed distance the collision term uses (``collision.box_signed_distance_fast``) on all pairs;
* guidance: ``guidance_loss`` + backward for one scene (B = 1); floor = SAT distance + backward.
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import statistics
import sys
import time

import numpy as np
import torch

from diffusearch import objectives as ob
from diffusearch.dynamics import rollout
from diffusearch.geometry import box_signed_distance, box_signed_distance_torch
from diffusearch.objectives.collision import box_signed_distance_fast
from diffusearch.provenance import write_section
from diffusearch.types import Prediction

AGENTS, T = 16, 80


def _scene_and_context():
    """A dense synthetic scene, agents at constant velocity, the 16 nearest to the ego kept."""
    from diffusearch.synthetic import make_scenario

    scene = make_scenario("dense_lane_change", seed=0)
    a, cur = scene.agents, scene.current
    k = np.arange(1, T + 1) * scene.dt_s
    ok = a.valid[:, cur]
    dist = np.where(ok, np.hypot(a.x[:, cur] - scene.ego_state[0], a.y[:, cur] - scene.ego_state[1]),
                    np.inf)
    idx = np.argsort(dist)[:AGENTS]
    if len(idx) < AGENTS:
        raise SystemExit(f"scene has only {len(idx)} agents, need {AGENTS}")
    x = a.x[idx, cur, None] + a.vx[idx, cur, None] * k
    y = a.y[idx, cur, None] + a.vy[idx, cur, None] * k
    agents = np.stack([x, y, np.repeat(a.heading[idx, cur, None], T, 1),
                       np.repeat(a.speed[idx, cur, None], T, 1)], -1)
    s0 = scene.ego_state
    ego = np.c_[s0[0] + s0[3] * np.cos(s0[2]) * k, s0[1] + s0[3] * np.sin(s0[2]) * k,
                np.full(T, s0[2]), np.full(T, s0[3])]
    pred = Prediction(ego=ego, agents=agents, agent_ids=a.ids[idx],
                      agent_size=np.c_[a.length[idx], a.width[idx]], agent_type=a.agent_type[idx],
                      agent_valid=np.ones((AGENTS, T), bool))
    return scene, ob.planning_context(scene, pred)


def _candidates(scene, n: int, rng) -> np.ndarray:
    """n bicycle rollouts with piecewise-constant random actions held 8 steps (like the MCTS)."""
    acts = np.repeat(np.c_[rng.uniform(-4, 2, (n, T // 8, 1)), rng.uniform(-0.05, 0.05, (n, T // 8, 1))]
                     .reshape(n, T // 8, 2), 8, axis=1)
    s0 = np.repeat(scene.ego_state[None], n, 0)
    return np.asarray(rollout(s0, acts, scene.vehicle), np.float64)


def _median_ms(fns: dict, repeats: int) -> dict:
    """Interleaved timing: every repeat runs each function once; returns {name: median ms}."""
    times = {k: [] for k in fns}
    for _ in range(repeats):
        for k, f in fns.items():
            t0 = time.perf_counter()
            f()
            times[k].append((time.perf_counter() - t0) * 1e3)
    return {k: statistics.median(v) for k, v in times.items()}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batches", type=int, nargs="+", default=[9, 256, 1024, 2304])
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--no-compile", action="store_true")
    ap.add_argument("--write", default=None, help="markdown file whose bench block is replaced")
    args = ap.parse_args()
    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    scene, ctx = _scene_and_context()
    objs = ob.ObjectiveSet.default()
    tctx = ob.torch_context(ctx)
    rows, notes = [], []

    sat_c = None if args.no_compile else torch.compile(box_signed_distance_torch, dynamic=True)
    fast_c = None if args.no_compile else torch.compile(box_signed_distance_fast, dynamic=True)
    for b in args.batches:
        cand = _candidates(scene, b, rng)
        ego = torch.tensor(cand, dtype=torch.float32)
        ego_boxes = torch.cat([ego[..., :3] - torch.tensor([*tctx.origin_xy, 0.0]).float(),
                               tctx.ego_size.expand(b, T, 2)], -1)[:, None]
        agents = tctx.agent_boxes[None]
        r_eager = ob.mcts_reward(objs, ctx, compile=False)
        fns = {"reward eager": lambda: r_eager(cand)}

        def floor_eager():
            with torch.no_grad():
                box_signed_distance_torch(ego_boxes, agents)

        slow = {"floor SAT eager": floor_eager}  # seconds per call at large B: fewer repeats

        def floor_fast():
            with torch.no_grad():
                box_signed_distance_fast(ego_boxes, agents)

        fns["floor closed-form SAT eager"] = floor_fast
        if not args.no_compile:
            r_comp = ob.mcts_reward(objs, ctx, compile=True)
            t0 = time.perf_counter()
            r_comp(cand)
            first = time.perf_counter() - t0
            with torch.no_grad():
                sat_c(ego_boxes, agents)
                fast_c(ego_boxes, agents)
            notes.append(f"B={b}: first compiled reward call {first:.1f} s")
            fns["reward compiled"] = lambda: r_comp(cand)

            def floor_comp():
                with torch.no_grad():
                    sat_c(ego_boxes, agents)

            def floor_fast_comp():
                with torch.no_grad():
                    fast_c(ego_boxes, agents)

            slow["floor SAT compiled"] = floor_comp
            fns["floor closed-form SAT compiled"] = floor_fast_comp
            rel = np.max(np.abs(r_comp(cand) - r_eager(cand)) / np.maximum(np.abs(r_eager(cand)), 1e-9))
            notes.append(f"B={b}: compiled vs eager reward, max relative difference {rel:.1e}")
        med = _median_ms(fns, args.repeats)
        med.update(_median_ms(slow, 3))
        if b <= 256:  # numpy floor: 25 s per call at B=1024 here
            eb, ab = np.broadcast_arrays(ego_boxes.numpy().astype(np.float64), agents.numpy())
            med["floor SAT numpy"] = _median_ms({"n": lambda: box_signed_distance(eb, ab)}, 3)["n"]
        for k, v in med.items():
            rows.append((f"MCTS B={b}", k, v, b * AGENTS * T / (v * 1e-3)))
        print(f"B={b}: " + ", ".join(f"{k} {v:.2f} ms" for k, v in med.items()), flush=True)

    # guidance: one scene, ego 80 steps, 16 agents, cost + backward
    loss = ob.guidance_loss(objs, ctx)
    ego1 = torch.tensor(_candidates(scene, 1, rng), dtype=torch.float32)
    e_box = torch.cat([ego1[..., :3] - torch.tensor([*tctx.origin_xy, 0.0]).float(),
                       tctx.ego_size.expand(1, T, 2)], -1)[:, None]

    def guidance():
        x = ego1.clone().requires_grad_(True)
        loss(x).sum().backward()

    def guidance_floor():
        x = e_box.clone().requires_grad_(True)
        box_signed_distance_torch(x, tctx.agent_boxes[None]).sum().backward()

    med = _median_ms({"guidance cost+backward": guidance, "floor SAT+backward": guidance_floor},
                     max(args.repeats, 50))
    for k, v in med.items():
        rows.append(("guidance B=1", k, v, AGENTS * T / (v * 1e-3)))
    print(", ".join(f"{k} {v:.2f} ms" for k, v in med.items()))

    when = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    load = os.getloadavg()[0]
    cmd = " ".join(["python benchmarks/bench_objectives.py", *sys.argv[1:]])
    lines = [f"Measured {when} by `{cmd}` on "
             f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch "
             f"{torch.__version__}, 1 thread; load average at the end {load:.1f}.", "",
             "| workload | evaluator | median ms | box pairs / s |", "|---|---|---|---|"]
    lines += [f"| {w} | {k} | {v:.2f} | {r:.2e} |" for w, k, v, r in rows]
    lines += [""] + [f"- {n}" for n in notes]
    block = "\n".join(lines)
    print(block)
    if args.write:
        write_section(args.write, "bench", block, opening="start")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

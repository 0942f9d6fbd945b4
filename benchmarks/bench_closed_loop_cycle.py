"""Planning-cycle time inside the closed loop: median (and p90, max) per-step ``plan`` time of a
benchmark row over short ``diffusearch.sim.simulate`` runs on synthetic and real scenes.

The first step of every scenario is reported separately ("first"): it pays the per-map work
(ESDF grid, lane STRtree) and, once per process, the imports and any compile.

    MALLOC_MMAP_THRESHOLD_=1000000000 MALLOC_TRIM_THRESHOLD_=1000000000 \
    MALLOC_TOP_PAD_=100000000 nice python benchmarks/bench_closed_loop_cycle.py \
        --planners cv_mcts --duration 3 --synthetic 2 --real 2 --md out/cycle.md
"""

from __future__ import annotations

import argparse
import collections
import os
import sys
import time
from pathlib import Path

import numpy as np

from diffusearch import map_index
from diffusearch.provenance import code_version, machine_line, write_section

STAGES = ("proposal", "context", "refine", "emergency_brake")


def _scenes(n_syn: int, n_real: int, duration: float):
    from diffusearch.sim.simulator import sim_steps

    out = []
    if n_syn:
        from diffusearch.synthetic import make_scenario

        kinds = ("cut_in", "lead_brake", "stopped_vehicle", "free_road", "merge_gap", "curve")
        out += [("synthetic", make_scenario(k, seed=0)) for k in kinds[:n_syn]]
    if n_real:
        from diffusearch.data import load_scenes

        real = []
        for s in load_scenes(split="val", max_scenes=4 * n_real):
            try:
                sim_steps(s, duration, min(duration, 8.0))
            except ValueError:
                continue
            real.append(("real", s))
            if len(real) == n_real:
                break
        out += real
    return out


RANDOM_MODEL_ROW = "diffusearch_random_weights"  # timing only: the model untrained


def _random_model_planner():
    """The ``diffusearch`` row (guided model proposal + MCTS) with an untrained model: the same
    computation per cycle as the shipped checkpoint, for timing before weights exist."""
    import torch

    from diffusearch.model import DiffusionModel
    from diffusearch.planner import Planner

    torch.manual_seed(0)
    return Planner(refiner="mcts", guidance=True, proposal="model", model=DiffusionModel())


class _StageTimer:
    """Wraps a planner's ``plan`` and keeps the per-stage times of its ``Plan.timings_s``."""

    def __init__(self, planner):
        self.planner, self.laps = planner, collections.defaultdict(list)

    def plan(self, scene):
        p = self.planner.plan(scene)
        for k, v in getattr(p, "timings_s", {}).items():
            self.laps[k].append(v)
        return p


def run(planners: list[str], n_syn: int, n_real: int, duration: float, agents: str,
        torch_threads: int = 0) -> list[dict]:
    """Closed-loop step times per (row, data kind); the rows take turns on every scene (scene
    outer, row inner) so that the machine's state is shared fairly by all rows."""
    import torch

    from diffusearch.rows import make_planner
    from diffusearch.sim.simulator import simulate

    if torch_threads > 0:  # 0: torch's default (what a plain caller of simulate gets)
        torch.set_num_threads(torch_threads)
    print(f"torch threads in the caller: {torch.get_num_threads()}", flush=True)
    scenes = _scenes(n_syn, n_real, duration)
    built = {n: _StageTimer(_random_model_planner() if n == RANDOM_MODEL_ROW else make_planner(n))
             for n in planners}
    steps = {(n, k): ([], []) for n in planners for k in ("synthetic", "real")}  # (rest, first)
    stage = {(n, k): collections.defaultdict(list) for n in planners for k in ("synthetic", "real")}
    for kind, s in scenes:
        for name in planners:
            timer = built[name]
            timer.laps.clear()
            ro = simulate(s, timer, agents=agents, duration_s=duration,
                          min_duration_s=min(duration, 8.0), planner_name=name)
            r = ro.info["planner_runtime_s"]
            steps[name, kind][1].append(r[0])
            steps[name, kind][0].extend(r[1:])
            for k, v in timer.laps.items():
                stage[name, kind][k].extend(v[1:])
    rows = []
    for name in planners:
        for kind in ("synthetic", "real"):
            rt, first = steps[name, kind]
            if not rt:
                continue
            a = 1e3 * np.asarray(rt)
            rows.append(dict(planner=name, data=kind, scenes=len(first), steps=len(a),
                             median_ms=float(np.median(a)), p90_ms=float(np.percentile(a, 90)),
                             max_ms=float(a.max()), first_ms=float(1e3 * np.median(first)),
                             stages={k: float(1e3 * np.median(stage[name, kind][k]))
                                     for k in STAGES if stage[name, kind][k]}))
            print(rows[-1], flush=True)
    return rows


def ratio_markdown(rows: list[dict], base: str = "pdm_closed") -> str:
    """Median and p90 of every row against ``base`` on the same scenes, and the stage split."""
    ref = {r["data"]: r for r in rows if r["planner"] == base}
    lines = [f"| planner | data | median ms | p90 ms | p90 / median | median / {base} | "
             f"p90 / {base} | " + " | ".join(f"{k} ms" for k in STAGES) + " |",
             "|---|---|---|---|---|---|---|" + "---|" * len(STAGES)]
    for r in rows:
        b = ref.get(r["data"])
        rm = f"{r['median_ms'] / b['median_ms']:.1f}" if b else "-"
        rp = f"{r['p90_ms'] / b['p90_ms']:.1f}" if b else "-"
        st = r.get("stages", {})
        lines.append(f"| {r['planner']} | {r['data']} | {r['median_ms']:.0f} | {r['p90_ms']:.0f} | "
                     f"{r['p90_ms'] / r['median_ms']:.2f} | {rm} | {rp} | "
                     + " | ".join(f"{st[k]:.1f}" if k in st else "-" for k in STAGES) + " |")
    return "\n".join(lines) + "\n"


def _reference_esdf(area, centre, size_m: float, res: float) -> np.ndarray:
    """The previous ``geometry.esdf_grid``: one shapely distance to the whole boundary per node."""
    import shapely

    n = int(np.ceil(size_m / res)) + 1
    o = np.asarray(centre, np.float64) - 0.5 * (n - 1) * res
    gx, gy = np.meshgrid(o[0] + res * np.arange(n), o[1] + res * np.arange(n))
    b = area.boundary
    shapely.prepare(b)
    shapely.prepare(area)
    d = shapely.distance(b, shapely.points(gx.ravel(), gy.ravel())).reshape(n, n)
    return np.where(shapely.contains_xy(area, gx, gy), -d, d).astype(np.float32)


def esdf_rows(n_syn: int, n_real: int, size_m: float = 120.0, res: float = 0.25) -> list[dict]:
    """ESDF build times: reference vs ``geometry.esdf_grid`` vs ``map_index.esdf`` after one snap step
    (a fresh map each; the values must agree)."""
    import dataclasses

    from diffusearch.geometry import esdf_grid

    rows = []
    for kind, s in _scenes(n_syn, n_real, 1.0):
        m = dataclasses.replace(s.map)
        c = np.round(s.ego_state[:2] / (size_m / 4)) * (size_m / 4)
        t0 = time.perf_counter()
        ref = _reference_esdf(m.drivable_area, c, size_m, res)
        t1 = time.perf_counter()
        new = esdf_grid(m.drivable_area, c, size_m, res)
        t2 = time.perf_counter()
        map_index.esdf(m, c, size_m, res)
        t3 = time.perf_counter()
        map_index.esdf(m, c + np.array([size_m / 4, 0.0]), size_m, res)
        t4 = time.perf_counter()
        rows.append(dict(scene=s.name, data=kind, ref_ms=1e3 * (t1 - t0), new_ms=1e3 * (t2 - t1),
                         map_ms=1e3 * (t3 - t2), step_ms=1e3 * (t4 - t3),
                         max_diff=float(np.abs(ref - new.values).max())))
        print(rows[-1], flush=True)
    return rows


def esdf_markdown(rows: list[dict]) -> str:
    lines = ["| scene | data | reference (whole boundary) ms | esdf_grid ms | Map.esdf first ms | "
             "Map.esdf next snap step ms | max abs diff m |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['scene']} | {r['data']} | {r['ref_ms']:.0f} | {r['new_ms']:.0f} | "
                     f"{r['map_ms']:.0f} | {r['step_ms']:.0f} | {r['max_diff']:.1e} |")
    return "\n".join(lines) + "\n"


def isolated_rows(planners: list[str], n_syn: int, n_real: int, repeats: int = 15) -> list[dict]:
    """Median ``plan`` time of the same scene repeated (no closed loop; after one warm-up)."""
    import torch

    from diffusearch.rows import make_planner

    torch.set_num_threads(1)
    rows = []
    scenes = _scenes(n_syn, n_real, 1.0)
    for name in planners:
        planner = _random_model_planner() if name == RANDOM_MODEL_ROW else make_planner(name)
        for kind, s in scenes:
            planner.plan(s)
            ts = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                planner.plan(s)
                ts.append(time.perf_counter() - t0)
            a = 1e3 * np.asarray(ts)
            rows.append(dict(planner=name, data=kind, scenes=1, steps=len(a),
                             median_ms=float(np.median(a)), p90_ms=float(np.percentile(a, 90)),
                             max_ms=float(a.max()), first_ms=float("nan")))
            print(rows[-1], flush=True)
    return rows


def _threads() -> int:
    import torch

    return torch.get_num_threads()


def markdown(rows: list[dict], cmd: str, label: str) -> str:
    date = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    lines = [f"{label} -- `{cmd}` ({date}, commit {code_version()}, {machine_line()}, "
             f"load {os.getloadavg()[0]:.1f}, caller's torch threads {_threads()})", "",
             "| planner | data | scenes | steps | median ms | p90 ms | max ms | first step ms |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['planner']} | {r['data']} | {r['scenes']} | {r['steps']} | "
                     f"{r['median_ms']:.0f} | {r['p90_ms']:.0f} | {r['max_ms']:.0f} | "
                     f"{r['first_ms']:.0f} |")
    return "\n".join(lines) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--planners", default="cv_mcts",
                    help=f"benchmark rows (sim.planners) or {RANDOM_MODEL_ROW!r}")
    ap.add_argument("--synthetic", type=int, default=2, help="synthetic scenes")
    ap.add_argument("--real", type=int, default=2, help="real val scenes")
    ap.add_argument("--duration", type=float, default=3.0, help="seconds per closed loop")
    ap.add_argument("--agents", default="log")
    ap.add_argument("--torch-threads", type=int, default=0,
                    help="set torch threads in the caller first (0: leave torch's default)")
    ap.add_argument("--label", default="")
    ap.add_argument("--esdf", action="store_true", help="only time the ESDF builds")
    ap.add_argument("--isolated", action="store_true",
                    help="only time plan() repeated on each scene (1 thread, no closed loop)")
    ap.add_argument("--md", default=None, help="append a markdown fragment to this file")
    ap.add_argument("--section", default=None,
                    help="with --md: replace this generated section of the file instead")
    args = ap.parse_args()
    if args.isolated:
        rows = isolated_rows(args.planners.split(","), args.synthetic, args.real)
        md = markdown(rows, "python " + " ".join(sys.argv), args.label)
        print(md)
        if args.md:
            with open(args.md, "a") as f:
                f.write(md + "\n")
        return 0
    if args.esdf:
        md = markdown([], "python " + " ".join(sys.argv), args.label).split("\n")[0] + "\n\n"
        md += esdf_markdown(esdf_rows(args.synthetic, args.real))
        print(md)
        if args.md:
            with open(args.md, "a") as f:
                f.write(md + "\n")
        return 0
    rows = run(args.planners.split(","), args.synthetic, args.real, args.duration, args.agents,
               args.torch_threads)
    md = markdown(rows, "python " + " ".join(sys.argv), args.label)
    if any(r["planner"] == "pdm_closed" for r in rows):
        md += "\n" + ratio_markdown(rows)
    print(md)
    if args.md and args.section:
        write_section(Path(args.md), args.section, md)
    elif args.md:
        Path(args.md).parent.mkdir(parents=True, exist_ok=True)
        with open(args.md, "a") as f:
            f.write(md + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

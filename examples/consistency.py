"""Trajectory consistency of refiners: how far does each refiner move the diffusion proposal?

For every scene ONE joint diffusion proposal is drawn (the same seed for all refiners) and refined
by each refiner ("mcts", "casadi", "pluto" and the reference "none"), each followed by the
Planner's emergency-brake stage (refiners do not brake; "none" stays the proposal). As in the
paper's trajectory consistency table, it reports the deviation between the initial and the
refined ego trajectory, ΔL2 [m], Δheading [rad], Δspeed [m/s] (time-averaged, then mean ± std
over scenes), and per refiner: the exact (python-fcl) collision rate with the predicted and with the recorded agents,
drivable-area violations, the mean shared objective value and the runtime (median, p90); for a
refiner that reports solver statuses (casadi) also, over the scenes it did not skip, the share
of optimal or acceptable ends, the statuses, iterations and the solve and refine times.

Usage (public API only)::

    python examples/consistency.py                      # embedded synthetic suite, shipped model
    python examples/consistency.py --data shared --n 40  # real recorded val scenes
    python examples/consistency.py --data /path/to/commonroad --out out/consistency_real
    python examples/consistency.py --refiners none,casadi --casadi-config solver=fatrop

Outputs in ``--out`` (default out/consistency): ``consistency.csv`` (one row per scene and
refiner), ``consistency.json`` (summary + settings), ``consistency.png`` (a few scenes).
"""

from __future__ import annotations

import argparse
import csv
import datetime
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

REFINERS = ("none", "mcts", "casadi", "pluto")
DRIVABLE_TOL_M = 0.3  # nuPlan's drivable_area_compliance max_violation_threshold
ESDF_RESOLUTION_M = 0.5  # drivable-area grid of the planning context (0.25 m costs 4x the time)
BRAKE_HORIZON_S, BRAKE_DECEL_MPS2 = 3.0, 6.0  # the Planner's emergency-brake stage (defaults)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", default=None,
                   help="CommonRoad data dir, or 'shared' for the default one (val split); "
                        "default: the embedded synthetic suite")
    p.add_argument("--n", type=int, default=30, help="number of scenes")
    p.add_argument("--seed", type=int, default=0, help="scene sampling and diffusion seed")
    p.add_argument("--out", default="out/consistency", help="output directory")
    p.add_argument("--refiners", default=",".join(REFINERS), help="comma-separated names")
    p.add_argument("--simulations", type=int, default=256, help="MCTS budget (simulations)")
    p.add_argument("--casadi-max-iter", type=int, default=None, help="IPOPT iteration limit")
    p.add_argument("--casadi-config", action="append", default=[], metavar="KEY=VALUE",
                   help="a CasadiConfig field for the casadi refiner (value parsed as JSON if "
                        "it can be, e.g. solver=fatrop, form=slack, hessian=limited-memory); "
                        "repeatable")
    p.add_argument("--proposal", choices=("model", "constant_velocity"), default="model",
                   help="proposal source (model falls back to constant velocity if absent)")
    p.add_argument("--checkpoint", default=None,
                   help="model directory or .safetensors (default: the shipped checkpoint)")
    p.add_argument("--figure-scenes", type=int, default=4, help="scenes drawn in the PNG")
    p.add_argument("--no-progress", action="store_true", help="disable the progress bar")
    p.add_argument("--markdown", default=None,
                   help="also write the result into this markdown file, between the markers "
                        "<!-- consistency:SECTION --> and <!-- /consistency:SECTION -->")
    p.add_argument("--section", default="synthetic", help="marker name for --markdown")
    return p.parse_args(argv)


# ----------------------------------------------------------------------------- inputs
def load_scenes(args) -> tuple[list, str]:
    """The scenes to evaluate and a label of their source."""
    if args.data is None:
        from diffusearch.synthetic import suite

        return suite(args.n, seed=args.seed), "synthetic suite"
    from diffusearch.data import load_scenes as load_real
    from diffusearch.data.paths import default_data_dir

    data_dir = default_data_dir() if args.data == "shared" else Path(args.data)
    if data_dir is None or not Path(data_dir).is_dir():
        raise SystemExit(f"--data: no CommonRoad data directory at {args.data!r}")
    scenes = load_real(split="val", data_dir=data_dir, max_scenes=args.n, seed=args.seed)
    return scenes, f"real val split ({data_dir})"


def make_proposer(kind: str, checkpoint: str | None = None):
    """``fn(scene, objectives, seed) -> Prediction`` and the name of what it uses."""
    from diffusearch.proposals import complete_prediction, constant_velocity_prediction

    if kind == "model":
        try:
            from diffusearch.model import DiffusionModel

            model = DiffusionModel.from_pretrained(checkpoint)

            def propose(scene, objs, seed):
                from diffusearch.objectives import planning_context

                # the guidance context, as the model builds it by default (constant-velocity
                # stand-in), but with the coarser ESDF of this script
                guide = planning_context(scene, constant_velocity_prediction(scene),
                                         esdf_resolution_m=ESDF_RESOLUTION_M)
                pred = model.propose(scene, objectives=objs, guidance=True, seed=seed,
                                     context=guide)
                return complete_prediction(scene, pred)

            return propose, "model"
        except Exception as exc:  # noqa: BLE001 -- the example must still run
            print(f"note: no diffusion model available ({exc!r}); "
                  "using constant-velocity proposals instead")
    return (lambda scene, objs, seed: constant_velocity_prediction(scene)), "constant_velocity"


def make_casadi_config(args) -> dict:
    """The CasadiConfig overrides of ``--casadi-max-iter`` and ``--casadi-config``."""
    casadi = {"max_iter": args.casadi_max_iter} if args.casadi_max_iter else {}
    for item in args.casadi_config:
        key, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"--casadi-config: expected KEY=VALUE, got {item!r}")
        try:
            casadi[key] = json.loads(value)
        except json.JSONDecodeError:
            casadi[key] = value
    return casadi


def make_refiners(names: list[str], args) -> dict:
    from diffusearch.refiners import get_refiner

    cfg = {"casadi": make_casadi_config(args)}
    return {n: get_refiner(n, **cfg.get(n, {})) for n in names}


def with_brake_stage(name: str, refinement, ctx):
    """The refinement as the Planner executes it: followed by its emergency-brake stage
    (3 s look-ahead, 6 m/s^2; refiners do not brake). The reference "none" stays the proposal.

    Returns:
        (the refinement with the executed trajectory and actions, whether the brake fired).
    """
    import dataclasses

    from diffusearch.refiners import emergency_brake

    if name == "none":
        return refinement, False
    traj, actions, braked = emergency_brake(refinement.trajectory, refinement.actions, ctx,
                                            round(BRAKE_HORIZON_S / ctx.dt_s),
                                            BRAKE_DECEL_MPS2)
    return dataclasses.replace(refinement, trajectory=traj, actions=actions), braked


# ----------------------------------------------------------------------------- measures
def deltas(initial: np.ndarray, refined: np.ndarray) -> tuple[float, float, float]:
    """Time-averaged ΔL2 [m], |Δheading| [rad], |Δspeed| [m/s] of two [T, 4] trajectories."""
    d_xy = np.hypot(refined[:, 0] - initial[:, 0], refined[:, 1] - initial[:, 1])
    d_h = np.abs((refined[:, 2] - initial[:, 2] + np.pi) % (2 * np.pi) - np.pi)
    d_v = np.abs(refined[:, 3] - initial[:, 3])
    return float(d_xy.mean()), float(d_h.mean()), float(d_v.mean())


def ego_boxes(traj: np.ndarray, vehicle) -> np.ndarray:
    """[T, 4] centre states -> [T, 5] boxes."""
    size = np.broadcast_to([vehicle.length_m, vehicle.width_m], (traj.shape[0], 2))
    return np.concatenate([traj[:, :3], size], axis=1)


def collides(traj, vehicle, boxes, valid) -> bool:
    """Exact python-fcl overlap of the ego plan with any agent box at the same step."""
    from diffusearch.geometry import fcl_first_collision

    t = min(traj.shape[0], boxes.shape[1])
    if boxes.shape[0] == 0 or t == 0:
        return False
    return fcl_first_collision(ego_boxes(traj[:t], vehicle), boxes[:, :t], valid[:, :t]) >= 0


def drivable_violation(traj, vehicle, drivable_area) -> bool:
    """True if an ego corner leaves the drivable area by more than 0.3 m at some step."""
    import shapely

    from diffusearch.geometry import box_corners

    pts = np.asarray(box_corners(ego_boxes(traj, vehicle))).reshape(-1, 2)
    outside = ~shapely.contains_xy(drivable_area, pts[:, 0], pts[:, 1])
    if not outside.any():
        return False
    dist = shapely.distance(drivable_area, shapely.points(pts[outside]))
    return bool(np.any(dist > DRIVABLE_TOL_M))


def evaluate(scene, prediction, ctx, objs, name, refinement, runtime_s,
             emergency_brake: bool = False) -> dict:
    """One CSV row: deviations, collisions, drivable area, objective, runtime (``status``,
    ``iterations``, ``solve_s``: the CasADi refiner's ``extras``)."""
    from diffusearch.objectives import mcts_reward

    init, ref = np.asarray(prediction.ego), np.asarray(refinement.trajectory)
    d_l2, d_h, d_v = deltas(init, ref)
    rec = scene.agents_future(ref.shape[0])
    return {
        "scene": scene.name, "dataset": scene.dataset, "refiner": name,
        "dl2_m": d_l2, "dheading_rad": d_h, "dspeed_mps": d_v,
        "collision_predicted": int(collides(ref, scene.vehicle, ctx.agent_boxes,
                                            ctx.agent_valid)),
        "collision_recorded": int(collides(ref, scene.vehicle, rec.boxes(), rec.valid)),
        "drivable_violation": int(drivable_violation(ref, scene.vehicle,
                                                     scene.map.drivable_area)),
        "objective": float(-np.asarray(mcts_reward(objs, ctx)(ref[None]))[0]),
        "runtime_s": runtime_s,
        "failed": int(refinement.failed),
        "emergency_brake": int(bool(emergency_brake)),
        "status": str(refinement.extras.get("solver_status", "")),
        "iterations": int(refinement.extras.get("iterations", 0)),
        "solve_s": float(refinement.extras.get("solve_s", float("nan"))),
    }


def summarise(rows: list[dict], names: list[str]) -> dict:
    """Per refiner: mean ± std of the deltas, rates, mean objective, runtime median/p90."""
    out = {}
    for name in names:
        r = [row for row in rows if row["refiner"] == name]
        col = lambda k, r=r: np.array([row[k] for row in r], np.float64)
        out[name] = {
            "scenes": len(r),
            **{f"{k}_{s}": float(f(col(k))) for k in ("dl2_m", "dheading_rad", "dspeed_mps")
               for s, f in (("mean", np.mean), ("std", np.std))},
            **{f"{k}_rate": float(col(k).mean()) for k in
               ("collision_predicted", "collision_recorded", "drivable_violation", "failed",
                "emergency_brake")},
            "objective_mean": float(col("objective").mean()),
            "runtime_median_s": float(np.median(col("runtime_s"))),
            "runtime_p90_s": float(np.percentile(col("runtime_s"), 90)),
        }
    return out


# converged: IPOPT's optimal and acceptable ends, fatrop's success (unified return status)
CONVERGED = ("Solve_Succeeded", "Solved_To_Acceptable_Level", "SOLVER_RET_SUCCESS")


def solver_summary(rows: list[dict], names: list[str]) -> dict:
    """Per refiner that reports a solver status (the scenes it did not skip): the share that
    converged (optimal or acceptable), the statuses, iterations and the solve / refine times."""
    out = {}
    for name in names:
        r = [row for row in rows if row["refiner"] == name and row["status"]
             and row["status"] != "skipped"]
        if not r or not np.isfinite([row["solve_s"] for row in r]).all():
            continue
        def col(k, r=r):
            return np.array([row[k] for row in r], np.float64)

        statuses: dict[str, int] = {}
        for row in r:
            statuses[row["status"]] = statuses.get(row["status"], 0) + 1
        out[name] = {
            "solved": len(r), "skipped": sum(row["refiner"] == name and row["status"] == "skipped"
                                             for row in rows),
            "converged_rate": float(np.mean([row["status"] in CONVERGED for row in r])),
            "statuses": statuses,
            "iterations_median": float(np.median(col("iterations"))),
            "solve_median_s": float(np.median(col("solve_s"))),
            "solve_p90_s": float(np.percentile(col("solve_s"), 90)),
            "refine_median_s": float(np.median(col("runtime_s"))),
            "refine_p90_s": float(np.percentile(col("runtime_s"), 90)),
        }
    return out


def format_solver_table(solvers: dict) -> str:
    """Markdown table of :func:`solver_summary` (empty if no refiner reports a status)."""
    if not solvers:
        return ""
    head = ("| refiner | solved (skipped) | optimal or acceptable | statuses | iterations "
            "(median) | solve median / p90 [ms] | refine median / p90 [ms] |")
    lines = [head, "|" + "---|" * 7]
    for name, s in solvers.items():
        statuses = ", ".join(f"{k} {v}" for k, v in sorted(s["statuses"].items()))
        lines.append(
            f"| {name} | {s['solved']} ({s['skipped']}) | {100 * s['converged_rate']:.0f} % "
            f"| {statuses} | {s['iterations_median']:.0f} "
            f"| {1e3 * s['solve_median_s']:.1f} / {1e3 * s['solve_p90_s']:.1f} "
            f"| {1e3 * s['refine_median_s']:.1f} / {1e3 * s['refine_p90_s']:.1f} |")
    return "\n".join(lines)


def format_table(summary: dict) -> str:
    """Markdown table of the summary (also printed)."""
    head = ("| refiner | ΔL2 [m] | Δheading [rad] | Δspeed [m/s] | coll. pred. | coll. rec. | "
            "drivable viol. | objective | runtime median / p90 [ms] | failed |")
    lines = [head, "|" + "---|" * 10]
    for name, s in summary.items():
        lines.append(
            f"| {name} | {s['dl2_m_mean']:.3f} ± {s['dl2_m_std']:.3f} "
            f"| {s['dheading_rad_mean']:.3f} ± {s['dheading_rad_std']:.3f} "
            f"| {s['dspeed_mps_mean']:.3f} ± {s['dspeed_mps_std']:.3f} "
            f"| {100 * s['collision_predicted_rate']:.1f} % "
            f"| {100 * s['collision_recorded_rate']:.1f} % "
            f"| {100 * s['drivable_violation_rate']:.1f} % | {s['objective_mean']:.4g} "
            f"| {1e3 * s['runtime_median_s']:.1f} / {1e3 * s['runtime_p90_s']:.1f} "
            f"| {100 * s['failed_rate']:.0f} % |")
    return "\n".join(lines)


# ----------------------------------------------------------------------------- outputs
def write_outputs(out: Path, rows: list[dict], summary: dict, meta: dict, figure) -> None:
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "consistency.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    with open(out / "consistency.json", "w") as f:
        json.dump({**meta, "summary": summary, "table": format_table(summary),
                   "solvers": meta.get("solvers", {})}, f, indent=2)
    if figure is not None:
        figure.savefig(out / "consistency.png", dpi=110)


def _frame(ax, pts: np.ndarray, aspect: float = 2.2, pad_m: float = 10.0) -> None:
    """Zoom to the plans ``pts`` [P, 2] with a width:height of ``aspect`` (equal axes)."""
    lo, hi = pts.min(0) - pad_m, pts.max(0) + pad_m
    c, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    half = np.maximum(half, [half[1] * aspect, half[0] / aspect])
    ax.set_xlim(c[0] - half[0], c[0] + half[0])
    ax.set_ylim(c[1] - half[1], c[1] + half[1])
    ax.set_aspect("equal", adjustable="box")


def draw_figure(examples: list[tuple], max_scenes: int):
    """A grid of scenes: map, agents, the initial plan and every refined plan."""
    if max_scenes <= 0 or not examples:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from diffusearch.viz import plot_scene

    # the scenes where the refiners disagree most are the interesting ones
    examples = sorted(examples, key=lambda e: -e[2])[:max_scenes]
    cols = min(2, len(examples))
    rows = math.ceil(len(examples) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(7 * cols, 3.4 * rows), squeeze=False)
    for ax, (scene, trajs, _) in zip(axes.ravel(), examples):
        plot_scene(ax, scene, trajectories=trajs, radius_m=60)
        _frame(ax, np.concatenate([t[:, :2] for t in trajs.values()]
                                  + [scene.ego_state[None, :2]]))
        ax.set_title(scene.name, fontsize=9)
    for ax in axes.ravel()[len(examples):]:
        ax.axis("off")
    fig.tight_layout()
    return fig


def write_markdown(path: Path, section: str, doc: dict) -> None:
    """Replace the block between the section's markers (appended if absent) with the result."""
    body = "\n".join([
        f"Command: `{doc['command']}`  ",
        f"Date: {doc['date_utc']} UTC; machine: {doc['machine']}  ",
        (f"Scenes: {doc['scenes']} from {doc['source']}; proposal: {doc['proposal']} "
        f"(seed {doc['seed']}); MCTS budget: {doc['mcts_simulations']} simulations; "
        f"wall time {doc['wall_s']:.0f} s"),
        "", doc["table"], ""]
        + ([("Solver statistics over the scenes a refiner did not skip (its proposal's "
             "objective > 0):"), "", doc["solver_table"], ""] if doc.get("solver_table") else []))
    start, end = f"<!-- consistency:{section} -->", f"<!-- /consistency:{section} -->"
    text = path.read_text() if path.exists() else ""
    block = f"{start}\n{body}\n{end}"
    if start in text and end in text:
        text = text[:text.index(start)] + block + text[text.index(end) + len(end):]
    else:
        text = text.rstrip() + "\n\n" + block + "\n"
    path.write_text(text)


# ----------------------------------------------------------------------------- main
def run(args) -> dict:
    """Run the comparison; returns the JSON document (also written to ``args.out``)."""
    import torch

    from diffusearch.objectives import ObjectiveSet, planning_context
    from diffusearch.provenance import machine_line
    from diffusearch.types import Budget

    t_start = time.perf_counter()
    torch.set_num_threads(1)
    names = [n.strip() for n in args.refiners.split(",") if n.strip()]
    scenes, source = load_scenes(args)
    if not scenes:
        raise SystemExit(f"no scenes from {source}")
    objs = ObjectiveSet.default()
    propose, proposal_kind = make_proposer(args.proposal, args.checkpoint)
    refiners = make_refiners(names, args)
    budget = Budget(simulations=args.simulations)
    rows, examples = [], []
    try:
        from tqdm import tqdm

        it = tqdm(scenes, desc="consistency", disable=args.no_progress, file=sys.stderr)
    except ImportError:
        it = scenes
    warmed = False
    for scene in it:
        prediction = propose(scene, objs, args.seed)  # ONE proposal for all refiners
        ctx = planning_context(scene, prediction, esdf_resolution_m=ESDF_RESOLUTION_M)
        if not warmed:  # first calls build NLPs / compile kernels: not part of the runtime
            for r in refiners.values():
                r.refine(prediction, ctx, objs, budget)
            warmed = True
        trajs, spread = {"initial": np.asarray(prediction.ego)}, 0.0
        for name, refiner in refiners.items():
            t0 = time.perf_counter()
            refinement, braked = with_brake_stage(name, refiner.refine(prediction, ctx, objs,
                                                                       budget), ctx)
            dt = time.perf_counter() - t0
            row = evaluate(scene, prediction, ctx, objs, name, refinement, dt, braked)
            rows.append(row)
            if name != "none":
                trajs[name] = np.asarray(refinement.trajectory)
                spread = max(spread, row["dl2_m"])
        examples.append((scene, trajs, spread))
    summary = summarise(rows, names)
    solvers = solver_summary(rows, names)
    meta = {
        "command": "python examples/consistency.py " + " ".join(sys.argv[1:]),
        "date_utc": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M"),
        "source": source, "scenes": len(scenes), "seed": args.seed, "proposal": proposal_kind,
        "machine": machine_line(), "refiners": names, "mcts_simulations": args.simulations,
        "drivable_tolerance_m": DRIVABLE_TOL_M, "esdf_resolution_m": ESDF_RESOLUTION_M,
        "objectives": list(objs.names), "solvers": solvers,
        "casadi_config": make_casadi_config(args),
    }
    meta["wall_s"] = time.perf_counter() - t_start
    figure = draw_figure(examples, args.figure_scenes)
    write_outputs(Path(args.out), rows, summary, meta, figure)
    doc = {**meta, "summary": summary, "table": format_table(summary),
           "solver_table": format_solver_table(solvers), "rows": rows}
    if args.markdown:
        write_markdown(Path(args.markdown), args.section, doc)
    return doc


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("MALLOC_MMAP_THRESHOLD_", "1000000000")
    args = parse_args(argv)
    t0 = time.perf_counter()
    doc = run(args)
    print(f"\nTrajectory consistency: {doc['scenes']} scenes from {doc['source']}, "
          f"proposal = {doc['proposal']}, seed {doc['seed']}")
    print(format_table(doc["summary"]))
    if doc["solver_table"]:
        print("\nsolver statistics (scenes not skipped):\n" + doc["solver_table"])
    print(f"\nwrote {args.out}/consistency.{{csv,json,png}} in {time.perf_counter() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())

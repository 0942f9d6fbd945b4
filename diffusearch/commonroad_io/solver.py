"""``diffusearch solve``: plan a CommonRoad scenario in closed loop, write and check its solution.

    diffusearch solve SCENARIO.xml[.gz] [--planner diffusearch|diffusion_mcts|pdm_closed|idm|...]
                      [--out DIR] [--vehicle-model KS|PM] [--vehicle-type BMW_320i]
                      [--cost-function JB1] [--max-duration 30] [--no-render]

For every planning problem of the file: the ego starts from the problem's initial state, the
scenario's obstacles are replayed from the log, the planner drives in closed loop
(:mod:`diffusearch.commonroad_io.loop`) until the goal region is reached or the time runs out.
Written to ``--out`` (default ``out/solve/<benchmark id>``), all at once at the end (nothing
half-written on failure):

* ``solution_<KS2:JB1:<id>:<version>>.xml``: the CommonRoad solution (commonroad-io's
  ``CommonRoadSolutionWriter``), one trajectory per planning problem on the scenario's time grid;
* ``<id>.repaired.xml`` when the declared time step was wrong (highD, SinD): the scenario with
  only ``timeStepSize`` corrected; the solution is on the true grid and checked against it;
* ``pp<id>.gif`` / ``.png``: the drive; ``summary.txt`` / ``summary.json``.

The solution is checked by commonroad-drivability-checker's solution checker in the same run.
Exit code 0: the checker accepts the solution; 1: written but not accepted; 2: bad input.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import math
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from diffusearch.commonroad_io import export, loop
from diffusearch.commonroad_io.problem import (
    MAX_DURATION_S,
    Problem,
    build_scene,
    prepare,
    why_not_reached,
)
from diffusearch.commonroad_io.reader import ScenarioInput, SolveInputError, read_scenario
from diffusearch.commonroad_io.render import render_drive
from diffusearch.metrics import BREAKDOWN, evaluate
from diffusearch.rows import PlannerUnavailable, make_planner
from diffusearch.types import DT_S, HISTORY_STEPS, Tracks, VehicleParams

DEFAULT_PLANNER = "pdm_closed"
GIF_MAX_FRAMES = 60


@dataclass(frozen=True)
class ProblemResult:
    """One planning problem's drive and verdict.

    Attributes:
        planning_problem_id: the problem.
        goal_reached: our closed loop reached the goal (commonroad-io's goal test).
        goal_time_step: file time step of the goal state (None: not reached).
        duration_s: simulated time [s]; time_limit: what ended it when the goal was not reached.
        collided, first_collision_s: with an obstacle (nuPlan's collision metric).
        collision: the first collision in words (track, nuPlan type, fault), empty if none.
        offroad: drivable-area compliance failed.
        metrics: every CLS component and ``score`` (nuPlan definitions).
        progress_reference: what the progress metric (EP) compares with.
        verdict: the solution checker's verdict.
        early_stop: the planner was held in the goal until its time interval opened.
        miss_reason: why the goal was not reached (empty when it was).
        render: written GIF/PNG paths.
    """

    planning_problem_id: int
    goal_reached: bool
    goal_time_step: int | None
    duration_s: float
    time_limit: str
    collided: bool
    first_collision_s: float | None
    collision: str
    offroad: bool
    metrics: dict
    progress_reference: str
    verdict: export.Verdict | None
    early_stop: bool
    miss_reason: str = ""
    render: tuple[str, ...] = ()


@dataclass(frozen=True)
class SolveResult:
    """What :func:`solve` did and what CommonRoad's checker says.

    Attributes:
        scenario: the input file; benchmark_id, version: its id and CommonRoad version.
        dataset, dataset_from: dataset name and where it was read from.
        dt_declared_s, dt_s: declared and used time step; time_base: how it was decided.
        planner, vehicle_model, vehicle_type, cost_function: what was stated in the solution.
        problems: one :class:`ProblemResult` per planning problem.
        solution_file: the written solution; checked_against: the scenario file it was checked
            against (the input, or the repaired copy); repaired_scenario: that copy or None.
        valid: the checker accepts the solution (None: not checked).
        summary: the printed summary; out_dir: where everything was written.
        notes: further remarks (one line each).
        seconds: wall time of the whole call.
    """

    scenario: str
    benchmark_id: str
    version: str
    dataset: str
    dataset_from: str
    dt_declared_s: float
    dt_s: float
    time_base: str
    planner: str
    vehicle_model: str
    vehicle_type: str
    cost_function: str
    problems: tuple[ProblemResult, ...]
    solution_file: str
    checked_against: str
    repaired_scenario: str | None
    valid: bool | None
    summary: str
    out_dir: str
    notes: tuple[str, ...] = ()
    seconds: float = 0.0

    @property
    def goal_reached(self) -> bool:
        return all(p.goal_reached for p in self.problems)


def vehicle_for(vehicle_type: str) -> VehicleParams:
    """The ego's :class:`VehicleParams` matching a CommonRoad vehicle type: its box, wheelbase
    a + b, reference point b ahead of the rear axle (CommonRoad's KS position), steering limits
    (the project's comfort limits where they are tighter)."""
    p = export.vehicle_parameters(vehicle_type)
    base = VehicleParams()
    return VehicleParams(length_m=float(p.l), width_m=float(p.w), wheelbase_m=float(p.a + p.b),
                         rear_axle_to_center_m=float(p.b),
                         max_accel_mps2=base.max_accel_mps2, max_decel_mps2=base.max_decel_mps2,
                         max_steer_rad=min(base.max_steer_rad, float(p.steering.max)),
                         max_steer_rate_radps=min(base.max_steer_rate_radps,
                                                  float(p.steering.v_max)),
                         max_speed_mps=min(base.max_speed_mps, float(p.longitudinal.v_max)))


def solve(path: str | Path, planner: str = DEFAULT_PLANNER, out: str | Path | None = None,
          vehicle_model: str = "KS", vehicle_type: str = "BMW_320i",
          cost_function: str = "JB1", max_duration_s: float = MAX_DURATION_S, seed: int = 0,
          render: bool = True, every: int | None = None, check: bool = True,
          verbose: bool = False) -> SolveResult:
    """Plan every planning problem of a CommonRoad scenario and write a checked solution.

    Args:
        path: CommonRoad scenario (2020a or 2018b, ``.xml`` or ``.xml.gz``).
        planner: a planner row of :func:`diffusearch.rows.make_planner`.
        out: output folder (default ``out/solve/<benchmark id>``).
        vehicle_model: "KS" or "PM" (what the solution states and the checker tests).
        vehicle_type: CommonRoad vehicle type ("BMW_320i", "FORD_ESCORT", "VW_VANAGON").
        cost_function: CommonRoad cost function named in the solution (JB1, SM1, ...).
        max_duration_s: longest drive when neither the goal nor the log limits it [s].
        seed: seeds every planning call.
        render: write a GIF and PNG per planning problem (``every``-th step in the GIF;
            default: every 2nd, fewer for long drives, at most ~60 frames).
        check: run the drivability checker's solution checker.
        verbose: print progress to stderr.
    Returns:
        A :class:`SolveResult`.
    Raises:
        SolveInputError: bad input (nothing written); ValueError: bad options;
        PlannerUnavailable: the planner cannot be built here.
    """
    t_all = time.perf_counter()
    vehicle_model, cost_function = vehicle_model.upper(), cost_function.upper()
    _check_options(vehicle_model, vehicle_type, cost_function)
    cr = read_scenario(path)
    vehicle = vehicle_for(vehicle_type)
    probs = [prepare(cr, pid, vehicle, max_duration_s)
             for pid in sorted(cr.problems.planning_problem_dict)]
    first = make_planner(planner)  # fail before anything is written
    if getattr(first, "wants_log", False):
        raise ValueError(f"planner {planner!r} replays a recorded ego; a CommonRoad planning "
                         "problem has none")
    out_dir = Path(out) if out is not None else Path("out") / "solve" / cr.benchmark_id
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", dir=out_dir.parent))
    try:
        runs: list[tuple[Problem, loop.LoopResult]] = []
        for k, prob in enumerate(probs):
            if verbose:
                print(f"planning problem {prob.id}: {planner}, up to {prob.steps} steps",
                      file=sys.stderr)
            pl = first if k == 0 else make_planner(planner)
            scene = build_scene(cr, prob, vehicle, extra_agents=_egos_as_agents(runs, prob))
            runs.append((prob, loop.run(scene, prob, pl, planner, vehicle_type, seed=seed)))
        result = _write_and_check(cr, runs, tmp, out_dir, planner, vehicle_model, vehicle_type,
                                  cost_function, render, every, check, t_all)
        out_dir.mkdir(parents=True, exist_ok=True)
        for f in tmp.iterdir():
            shutil.move(str(f), str(out_dir / f.name))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return result


def _check_options(vehicle_model: str, vehicle_type: str, cost_function: str) -> None:
    if vehicle_model not in export.VEHICLE_MODELS:
        raise ValueError(f"vehicle_model {vehicle_model!r}: expected one of "
                         f"{export.VEHICLE_MODELS}")
    if vehicle_type not in export.VEHICLE_TYPES:
        raise ValueError(f"vehicle_type {vehicle_type!r}: expected one of {export.VEHICLE_TYPES}")
    # lazy: commonroad-io takes ~0.7 s to import; only CommonRoad I/O needs it
    from commonroad.common.solution import SupportedCostFunctions

    ok = [c.name for c in SupportedCostFunctions[vehicle_model].value]
    if cost_function not in ok:
        raise ValueError(f"cost_function {cost_function!r}: {vehicle_model} supports {ok}")


def _egos_as_agents(runs, prob: Problem) -> Tracks | None:
    """The egos of the problems solved so far as replayed agents on ``prob``'s time axis
    (column HISTORY_STEPS = its start), so that later egos plan around earlier ones."""
    if not runs:
        return None
    cols = HISTORY_STEPS + prob.steps + 81
    parts = []
    for other, res in runs:
        e = res.rollout.ego
        idx = np.arange(e.shape[0]) + int(round((other.t0_s - prob.t0_s) / DT_S)) + HISTORY_STEPS
        keep = (idx >= 0) & (idx < cols)
        arr = {k: np.zeros((1, cols)) for k in ("x", "y", "heading", "speed", "vx", "vy")}
        for k, col in (("x", e[:, 0]), ("y", e[:, 1]), ("heading", e[:, 2]),
                       ("speed", e[:, 3]), ("vx", e[:, 3] * np.cos(e[:, 2])),
                       ("vy", e[:, 3] * np.sin(e[:, 2]))):
            arr[k][0, idx[keep]] = col[keep]
        valid = np.zeros((1, cols), bool)
        valid[0, idx[keep]] = True
        veh = res.rollout.vehicle
        parts.append(Tracks(ids=np.array([-1000 - other.id]), length=np.array([veh.length_m]),
                            width=np.array([veh.width_m]), agent_type=np.zeros(1, np.int8),
                            valid=valid, dt_s=DT_S, t0_s=prob.t0_s - HISTORY_STEPS * DT_S,
                            **arr))
    return Tracks.concat(parts)


def _write_and_check(cr: ScenarioInput, runs, tmp: Path, out_dir: Path, planner: str,
                     vehicle_model: str, vehicle_type: str, cost_function: str, render: bool,
                     every: int | None, check: bool, t_all: float) -> SolveResult:
    # lazy: commonroad-io takes ~0.7 s to import; only CommonRoad I/O needs it
    from commonroad.common.solution import (
        CommonRoadSolutionWriter,
        CostFunction,
        PlanningProblemSolution,
        Solution,
        VehicleModel,
        VehicleType,
    )
    from commonroad.scenario.trajectory import Trajectory

    tb = cr.time_base
    pp_solutions, misses = [], {}
    for prob, res in runs:
        ro = res.rollout
        k_last = res.goal_step if res.goal_step is not None else \
            int(math.floor(prob.file_step(ro.ego.shape[0] - 1) + 1e-6))
        k_last = max(k_last, prob.k0 + 1)
        samples, ks = export.sample_on_grid(ro.ego, res.heading_unwrapped, ro.ego_steer,
                                            prob.k0, k_last, prob.dt_file_s)
        states = export.solution_states(samples, ks, vehicle_model, prob.pp.initial_state)
        if res.goal_step is None:
            misses[prob.id] = why_not_reached(prob, ks, samples)
        pp_solutions.append(PlanningProblemSolution(
            planning_problem_id=prob.id, vehicle_model=VehicleModel[vehicle_model],
            vehicle_type=VehicleType[vehicle_type], cost_function=CostFunction[cost_function],
            trajectory=Trajectory(int(ks[0]), states)))
    runtime = sum(float(np.sum(r.rollout.info["planner_runtime_s"])) for _, r in runs)
    solution = Solution(cr.scenario.scenario_id, pp_solutions, date=datetime.datetime.now(),
                        computation_time=runtime)
    writer = CommonRoadSolutionWriter(solution)
    sol_name = f"solution_{solution.benchmark_id}.xml"
    writer.write_to_file(output_path=str(tmp), filename=sol_name, overwrite=True)
    checked = cr.path
    repaired = None
    if tb.repaired:
        repaired = f"{cr.benchmark_id}.repaired.xml"
        (tmp / repaired).write_bytes(export.repaired_xml(cr.xml, tb.declared_s, tb.true_s, tb.note))
        checked = tmp / repaired
    report = export.check_solution(checked, tmp / sol_name) if check else None
    results = []
    for prob, res in runs:
        results.append(_problem_result(prob, res, report, tmp if render else None, every,
                                       misses.get(prob.id, "")))
    final_checked = str(out_dir / repaired) if repaired else str(cr.path)
    base = SolveResult(
        scenario=str(cr.path), benchmark_id=cr.benchmark_id, version=cr.version,
        dataset=cr.dataset, dataset_from=cr.dataset_from, dt_declared_s=tb.declared_s,
        dt_s=tb.true_s, time_base=tb.note, planner=planner, vehicle_model=vehicle_model,
        vehicle_type=vehicle_type, cost_function=cost_function, problems=tuple(results),
        solution_file=str(out_dir / sol_name), checked_against=final_checked,
        repaired_scenario=str(out_dir / repaired) if repaired else None,
        valid=None if report is None else bool(report.valid), summary="", out_dir=str(out_dir),
        notes=cr.notes + _report_notes(report),
        seconds=time.perf_counter() - t_all)
    text = summary_text(base)
    result = dataclasses.replace(base, summary=text)
    (tmp / "summary.txt").write_text(text + "\n")
    (tmp / "summary.json").write_text(json.dumps(_jsonable(result), indent=2) + "\n")
    return result


def _report_notes(report) -> tuple[str, ...]:
    """The checker's scenario-wide failures (all problems solved, egos collision-free)."""
    if report is None:
        return ()
    out = []
    if not report.all_problems_solved:
        out.append("the checker: not every planning problem has a solution")
    if not report.ego_collision_free:
        out.append("the checker: the egos of two planning problems collide")
    return tuple(out)


def _problem_result(prob: Problem, res: loop.LoopResult, report, render_dir: Path | None,
                    every: int | None, miss: str) -> ProblemResult:
    ro = res.rollout
    rep = evaluate(ro)
    first = rep.details.get("first_collision_step")
    paths: tuple[str, ...] = ()
    if render_dir is not None:
        n = ro.ego.shape[0]
        step = every if every is not None else max(2, -(-n // GIF_MAX_FRAMES))
        paths = tuple(p.name for p in render_drive(ro, prob, render_dir / f"pp{prob.id}.gif",
                                                   every=step))
    recs = rep.details.get("collisions") or []
    what = ""
    if recs:
        c = recs[0]
        what = (f"first at {c['step'] * DT_S:.1f} s with obstacle {c['track_id']} "
                f"({c['type'].lower()}, {'at fault' if c['at_fault'] else 'not at fault'})")
        if c["step"] == 0:
            what += "; the planning problem's initial state already overlaps it"
    ref = ("the route to the goal (no recorded ego: EP = progress / route length to the goal)"
           if len(prob.reference) else "none: the goal has no position, EP not applicable "
                                       "(scored 1 by nuPlan's convention)")
    return ProblemResult(
        planning_problem_id=prob.id, goal_reached=res.goal_step is not None,
        goal_time_step=res.goal_step, duration_s=float((ro.ego.shape[0] - 1) * DT_S),
        time_limit=prob.time_limit, collided=first is not None,
        first_collision_s=None if first is None else float(first * DT_S), collision=what,
        offroad=rep.scores["drivable_area_compliance"] < 1.0, metrics=dict(rep.scores),
        progress_reference=ref,
        verdict=None if report is None else report.problems.get(prob.id),
        early_stop=res.early_stop, miss_reason=miss, render=paths)


def summary_text(r: SolveResult) -> str:
    """The short summary printed by the command (and written to summary.txt)."""
    lines = [(f"diffusearch solve {Path(r.scenario).name}: {r.benchmark_id} "
              f"(CommonRoad {r.version}, dataset {r.dataset} from the {r.dataset_from})")]
    if r.dt_s != r.dt_declared_s:
        lines.append(f"time base: {r.time_base}; the solution is on {r.dt_s:g} s steps and "
                     f"checked against {Path(r.checked_against).name} (the scenario with only "
                     f"timeStepSize corrected, written beside it)")
    else:
        lines.append(f"time base: {r.time_base}; checked against the input file")
    lines.append(f"planner {r.planner}; solution: vehicle model {r.vehicle_model}, vehicle type "
                 f"{r.vehicle_type}, cost function {r.cost_function}; obstacles replayed from "
                 "the log")
    for p in r.problems:
        if p.goal_reached:
            goal = f"goal reached at time step {p.goal_time_step} ({p.duration_s:.1f} s)"
        else:
            goal = (f"goal NOT reached in {p.duration_s:.1f} s (stopped at {p.time_limit}: "
                    f"{p.miss_reason})")
        col = "none" if not p.collided else f"yes, {p.collision}"
        cls = ", ".join(f"{k} {p.metrics[m]:.2f}" for k, m in BREAKDOWN.items())
        lines.append(f"planning problem {p.planning_problem_id}: {goal}; collisions: {col}; "
                     f"off-road: {'yes' if p.offroad else 'no'}; CLS {p.metrics['score']:.3f} "
                     f"({cls}; EP against {p.progress_reference})")
        if p.early_stop:
            lines.append("  held inside the goal until its time interval opened")
        v = p.verdict
        if v is not None:
            parts = [("feasible" if v.feasible else f"INFEASIBLE ({v.diagnosis})")
                     + f" for {r.vehicle_model} {r.vehicle_type}",
                     "goal reached" if v.goal_reached else "goal NOT reached",
                     "starts at the initial state" if v.starts_at_initial_state
                     else "does NOT start at the initial state",
                     "collision-free" if v.collision_free else "COLLIDES with an obstacle",
                     "on the road" if v.on_road else "leaves the road"]
            lines.append(f"  checker: {'VALID' if v.valid else 'INVALID'}: " + ", ".join(parts))
    if r.valid is not None:
        lines.append(f"verdict (commonroad-drivability-checker solution checker): "
                     f"{'VALID' if r.valid else 'NOT VALID'}")
    lines += [f"note: {n}" for n in r.notes]
    files = [Path(r.solution_file).name] + ([Path(r.repaired_scenario).name]
                                           if r.repaired_scenario else [])
    files += [f for p in r.problems for f in p.render] + ["summary.txt", "summary.json"]
    lines.append(f"wrote {r.out_dir}/: " + ", ".join(files))
    return "\n".join(lines)


def _jsonable(obj):
    if dataclasses.is_dataclass(obj):
        out = {f.name: _jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
        if isinstance(obj, export.Verdict):
            out["valid"] = obj.valid
        return out
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, (np.floating, np.integer, np.bool_)):
        return obj.item()
    return obj


# ----------------------------------------------------------------------------- CLI
def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", help="CommonRoad scenario file (.xml or .xml.gz, 2020a or 2018b)")
    p.add_argument("--planner", default=DEFAULT_PLANNER,
                   help="planner row: diffusearch, diffusion_mcts, pdm_closed, idm, ... "
                        f"(default {DEFAULT_PLANNER})")
    p.add_argument("--out", default=None, help="output folder (default out/solve/<benchmark id>)")
    p.add_argument("--vehicle-model", default="KS", choices=export.VEHICLE_MODELS)
    p.add_argument("--vehicle-type", default="BMW_320i", choices=export.VEHICLE_TYPES)
    p.add_argument("--cost-function", default="JB1", choices=export.COST_FUNCTIONS)
    p.add_argument("--max-duration", type=float, default=MAX_DURATION_S,
                   help="longest drive when neither the goal nor the log limits it [s]")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--every", type=int, default=None,
                   help="GIF: draw every N-th step (default 2, at most ~60 frames)")
    p.add_argument("--no-render", action="store_true", help="skip the GIF/PNG")


def run(args: argparse.Namespace) -> int:
    try:
        res = solve(args.scenario, planner=args.planner, out=args.out,
                    vehicle_model=args.vehicle_model, vehicle_type=args.vehicle_type,
                    cost_function=args.cost_function, max_duration_s=args.max_duration,
                    seed=args.seed, render=not args.no_render, every=args.every, verbose=True)
    except SolveInputError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except (PlannerUnavailable, KeyError, ValueError) as e:
        msg = e.args[0] if isinstance(e, KeyError) and e.args else str(e)
        print(f"error: {msg}", file=sys.stderr)
        return 2
    print(res.summary)
    return 0 if res.valid else 1

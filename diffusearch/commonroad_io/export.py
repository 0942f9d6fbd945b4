"""Solution files and their check by CommonRoad's own tools.

* :func:`solution_states`: the executed 10 Hz ego sampled on the scenario's (true) time grid, as
  commonroad-io KS states (position = the vehicle centre, steering angle, velocity, orientation
  continuous from the initial one) or PM states (position, velocity x / y).
* :func:`repaired_xml`: the scenario text with only its ``timeStepSize`` corrected (obstacles,
  goal time steps and everything else verbatim), for files whose declared step is wrong;
  CommonRoad's checker reads the declared step, so the solution is checked against this copy.
* :func:`check_solution`: commonroad-drivability-checker's solution checker run on the files as
  written (every check of ``valid_solution``, each reported separately) plus a diagnosis of the
  first infeasible transition.
"""

from __future__ import annotations

import io
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import cast

import numpy as np

from diffusearch.data.commonroad import read_bytes
from diffusearch.types import DT_S

VEHICLE_MODELS = ("KS", "PM")
VEHICLE_TYPES = ("BMW_320i", "FORD_ESCORT", "VW_VANAGON")
COST_FUNCTIONS = ("JB1", "SA1", "WX1", "SM1", "SM2", "SM3", "MW1", "TR1", "TR2")


def vehicle_parameters(vehicle_type: str):
    """commonroad vehicle parameters (``vehiclemodels``) of a CommonRoad vehicle type."""
    # lazy: drivability checker, only for CommonRoad checks
    from commonroad_dc.feasibility.vehicle_dynamics import VehicleParameterMapping

    return VehicleParameterMapping[vehicle_type].value


def sample_on_grid(ego: np.ndarray, heading: np.ndarray, steer: np.ndarray, k0: int,
                   k_last: int, dt_file_s: float) -> tuple[np.ndarray, np.ndarray]:
    """States at file steps k0..k_last from 10 Hz samples (linear interpolation; exact where the
    file step is a multiple of 0.1 s).

    Returns:
        ([K, 5] x, y, heading (unwrapped), speed, steering angle; [K] file steps).
    """
    ks = np.arange(k0, k_last + 1)
    f = (ks - k0) * dt_file_s / DT_S
    f = np.where(np.abs(f - np.round(f)) < 1e-6, np.round(f), f)
    lo = np.clip(np.floor(f).astype(int), 0, len(ego) - 1)
    hi = np.clip(lo + 1, 0, len(ego) - 1)
    u = (f - lo)[:, None]
    cols = np.c_[ego[:, :2], heading, ego[:, 3], steer]
    return (1 - u) * cols[lo] + u * cols[hi], ks


def solution_states(samples: np.ndarray, steps: np.ndarray, vehicle_model: str,
                    initial) -> list:
    """commonroad-io states of the solution trajectory; the first one is the planning problem's
    initial state as given (the checker compares them with a 0.1 tolerance)."""
    # lazy: commonroad-io takes ~0.7 s to import; only CommonRoad I/O needs it
    from commonroad.scenario.state import KSState, PMState

    out: list[KSState | PMState] = []
    for k, (x, y, h, v, d) in zip(steps, samples):
        if len(out) == 0:
            x, y = (float(c) for c in np.asarray(initial.position, float)[:2])
            h, v = float(initial.orientation), float(initial.velocity)
        if vehicle_model == "KS":
            out.append(KSState(time_step=int(k), position=np.array([x, y]),
                               steering_angle=float(d), velocity=float(v), orientation=float(h)))
        else:
            out.append(PMState(time_step=int(k), position=np.array([x, y]),
                               velocity=float(v * math.cos(h)),
                               velocity_y=float(v * math.sin(h))))
    return out


def repaired_xml(xml: bytes, declared_s: float, true_s: float, reason: str) -> bytes:
    """The scenario with ``timeStepSize`` set to the true step and a comment saying why."""
    text = xml.decode("utf-8")
    m = re.search(r"<commonRoad\b[^>]*>", text)
    if m is None:
        raise ValueError("no <commonRoad> root element")
    root = re.sub(r'timeStepSize="[^"]*"', f'timeStepSize="{true_s:g}"', m.group(0), count=1)
    note = (f"<!-- diffusearch solve: timeStepSize {declared_s:g} -> {true_s:g} s; "
            f"{reason.replace('--', '-')}. Nothing else changed. -->\n")
    return (text[:m.start()] + note + root + text[m.end():]).encode("utf-8")


@dataclass(frozen=True)
class Verdict:
    """What commonroad-drivability-checker says about one planning problem's solution.

    Attributes:
        feasible: the trajectory is feasible for the stated vehicle model and type.
        infeasible_transition: index of the first infeasible transition (None: feasible).
        diagnosis: why that transition is infeasible (empty when feasible).
        goal_reached, starts_at_initial_state: the checker's goal and start checks.
        collision_free: no collision with the scenario's obstacles.
        on_road: inside the lanelet network's road boundary.
        messages: the checker's messages of failed checks.
    """

    feasible: bool
    infeasible_transition: int | None
    diagnosis: str
    goal_reached: bool
    starts_at_initial_state: bool
    collision_free: bool
    on_road: bool
    messages: tuple[str, ...] = ()

    @property
    def valid(self) -> bool:
        """``valid_solution``'s verdict for this problem."""
        return (self.feasible and self.goal_reached and self.starts_at_initial_state
                and self.collision_free and self.on_road)


@dataclass(frozen=True)
class CheckReport:
    """The checker's verdict on a solution file.

    Attributes:
        scenario_file: the scenario the solution was checked against.
        solution_file: the checked file.
        valid: ``valid_solution``'s overall verdict (all problems solved, no ego-ego collision).
        all_problems_solved, ego_collision_free: the checks over all problems.
        problems: {planning problem id: Verdict}.
    """

    scenario_file: str
    solution_file: str
    valid: bool
    all_problems_solved: bool
    ego_collision_free: bool
    problems: dict


def _run_check(fn, *args) -> tuple[bool, str]:
    """(passed, message) of one checker function that raises on failure."""
    try:
        return bool(fn(*args)), ""
    except Exception as e:  # noqa: BLE001 - the checker raises its own exception classes
        text = str(e).strip()
        return False, f"{type(e).__name__}: {text.splitlines()[0] if text else ''}"


def check_solution(scenario_file: Path, solution_file: Path) -> CheckReport:
    """Run commonroad-drivability-checker's solution checker on the written files."""
    # lazy: commonroad-io takes ~0.7 s to import; only CommonRoad I/O needs it
    from commonroad.common.file_reader import CommonRoadFileReader
    from commonroad.common.solution import CommonRoadSolutionReader
    from commonroad.common.util import FileFormat
    # lazy: drivability checker, only for CommonRoad checks
    from commonroad_dc.feasibility import solution_checker as sc

    scenario, pps = CommonRoadFileReader(io.BytesIO(read_bytes(Path(scenario_file))),
                                         file_format=FileFormat.XML).open()
    solution = CommonRoadSolutionReader.open(str(solution_file))
    solved, _ = _run_check(sc.solved_all_problems, pps, solution)
    ego_free, ego_msg = _run_check(lambda *a: not sc.ego_collision(*a), scenario, pps, solution)
    try:
        feas = sc.solution_feasible(solution, scenario.dt, pps)
        feas_msg = ""
    except Exception as e:  # noqa: BLE001
        feas, feas_msg = {}, f"{type(e).__name__}: {e}"
    verdicts = {}
    for pps_sol in solution.planning_problem_solutions:
        pid = pps_sol.planning_problem_id
        one = type(solution)(solution.scenario_id, [pps_sol])
        sub = type(pps)([pps.planning_problem_dict[pid]])
        checks = {
            "goal": _run_check(sc.goal_reached, scenario, sub, one),
            "start": _run_check(sc.starts_at_correct_state, one, sub),
            "obstacles": _run_check(lambda *a: not sc.obstacle_collision(*a), scenario, sub, one),
            "road": _run_check(lambda *a: not sc.boundary_collision(*a), scenario, sub, one),
        }
        ok, inputs, _ = feas.get(pid, (False, None, None))
        n_in = len(inputs.state_list) if inputs is not None and not ok else None
        bad = (n_in - 1 if n_in else 0) if not ok else None
        diag = "" if ok else (diagnose(pps_sol, scenario.dt, cast(int, bad)) if inputs is not None
                              else feas_msg)
        msgs = tuple(m for _, m in checks.values() if m) + ((feas_msg,) if feas_msg else ())
        verdicts[pid] = Verdict(
            feasible=bool(ok), infeasible_transition=bad, diagnosis=diag,
            goal_reached=checks["goal"][0], starts_at_initial_state=checks["start"][0],
            collision_free=checks["obstacles"][0], on_road=checks["road"][0],
            messages=msgs + ((ego_msg,) if ego_msg else ()))
    valid = solved and ego_free and bool(verdicts) and all(v.valid for v in verdicts.values())
    return CheckReport(scenario_file=str(scenario_file), solution_file=str(solution_file),
                       valid=valid, all_problems_solved=solved, ego_collision_free=ego_free,
                       problems=verdicts)


def diagnose(pp_solution, dt_s: float, transition: int) -> str:
    """Why transition ``transition`` of a KS / PM trajectory is infeasible: the steering rate,
    yaw change, acceleration or speed it needs against the vehicle type's limits."""
    states = pp_solution.trajectory.state_list
    if transition is None or transition + 1 >= len(states):
        return "the checker could not reconstruct an input"
    p = vehicle_parameters(pp_solution.vehicle_type.name)
    a, b = states[transition], states[transition + 1]
    t = f"transition {transition} (time step {a.time_step} -> {b.time_step})"
    if pp_solution.vehicle_model.name == "PM":
        acc = np.hypot(b.velocity - a.velocity, b.velocity_y - a.velocity_y) / dt_s
        return (f"{t}: needs |acceleration| {acc:.2f} m/s^2 (PM limit "
                f"{p.longitudinal.a_max:g} m/s^2) or its positions and velocities disagree")
    if a.velocity > p.longitudinal.v_max:
        return (f"{t}: speed {a.velocity:.1f} m/s is above {pp_solution.vehicle_type.name}'s "
                f"v_max {p.longitudinal.v_max:g} m/s (no positive acceleration exists there, "
                "and the checker's input search, started at zero input, finds no gradient)")
    wb = p.a + p.b
    dpsi = (b.orientation - a.orientation + math.pi) % (2 * math.pi) - math.pi
    v = max(abs(a.velocity), 1e-3)
    need = math.atan(wb * dpsi / dt_s / v)
    rate = (need - a.steering_angle) / dt_s
    acc = (b.velocity - a.velocity) / dt_s
    lon = p.longitudinal
    lim_a = lon.a_max * (lon.v_switch / v if v > lon.v_switch else 1.0)
    parts = []
    if abs(rate) > p.steering.v_max:
        parts.append(f"steering rate {rate:.2f} rad/s from the written steering angle "
                     f"{a.steering_angle:.3f} rad (limit {p.steering.v_max:g})")
    if abs(need) > p.steering.max:
        parts.append(f"steering angle {need:.2f} rad (limit {p.steering.max:g})")
    if acc > lim_a or acc < -lon.a_max:
        parts.append(f"acceleration {acc:.2f} m/s^2 (limit {lim_a:.2f} at {v:.1f} m/s)")
    if not parts:
        parts.append("position/orientation residual above the checker's tolerance (2 cm, "
                     "0.03 rad) with every admissible input")
    return f"{t}: needs " + "; ".join(parts)

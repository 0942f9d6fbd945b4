"""One CommonRoad planning problem as the project sees it: ego, goal, route, time limits, Scene.

* The ego is the planning problem's initial state (position = the vehicle's centre, as
  CommonRoad's KS model and collision checker take it), not a recorded vehicle; its 2 s of
  history are extrapolated backwards at constant velocity (the planners read a history).
* The goal region is CommonRoad's: any of the goal states, each with an optional position
  (shape or lanelets), time-step interval, velocity and orientation interval; it is tested with
  commonroad-io's own ``GoalRegion.is_reached`` on the states the solution will contain.
* The route is the shortest lane sequence (successors, lane changes to same-direction
  neighbours) from the ego's lanelet to a lanelet overlapping the goal, extended ahead along
  successors; no such sequence raises :class:`~diffusearch.commonroad_io.reader.SolveInputError`.
* The reference path to the goal (the route's centre line from the ego up to where it enters
  the goal) replaces the recorded expert of the benchmark in the progress metric.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import shapely

from diffusearch import map_index
from diffusearch.commonroad_io.reader import ScenarioInput, SolveInputError, goal_geometries
from diffusearch.data.route import extend_ahead
from diffusearch.dynamics import wrap_angle
from diffusearch.types import DT_S, HISTORY_STEPS, Map, Scene, Tracks, VehicleParams

LANE_CHANGE_COST_M = 20.0  # route search: a lane change costs like this many metres of lane
ROUTE_AHEAD_M = 150.0  # the route goes on past the goal lanelet this far (successors)
MAX_DURATION_S = 30.0  # without a time limit in the goal or the log, stop after this long


@dataclass(frozen=True)
class Problem:
    """A planning problem prepared for the closed loop.

    Attributes:
        id: planning problem id.
        pp: the commonroad-io ``PlanningProblem``.
        initial: [4] initial centre state (x, y, heading, speed).
        accel0, steer0: initial acceleration [m/s^2] and steering angle [rad].
        k0: initial time step (file steps); t0_s = k0 x true step.
        dt_file_s: the scenario's (true) step; solution states lie on its grid.
        route: lane ids from the ego's lanelet to the goal and on.
        goal_lanes: lanelets overlapping the goal position (empty: no position).
        reference: [P, 2] route centre line from the ego to the goal entry (empty: no position).
        goal_geoms: shapely geometry per goal state (None: no position).
        t_end_s: when the time runs out (goal interval end, end of the log, or the cap).
        time_limit: one line saying which limit ``t_end_s`` is.
        stop_in_goal: whether a goal state allows standing still (velocity interval holds 0).
        goal_start_s: earliest time any goal state accepts [s] (None: from the start).
        goal_speed_max: largest goal velocity accepted [m/s] (None: unconstrained).
        goal_speed_min: smallest goal velocity accepted [m/s] (None: unconstrained).
    """

    id: int
    pp: Any
    initial: np.ndarray
    accel0: float
    steer0: float
    k0: int
    dt_file_s: float
    route: tuple[int, ...]
    goal_lanes: tuple[int, ...]
    reference: np.ndarray
    goal_geoms: tuple
    t_end_s: float
    time_limit: str
    stop_in_goal: bool
    goal_start_s: float | None
    goal_speed_max: float | None
    goal_speed_min: float | None

    @property
    def t0_s(self) -> float:
        return self.k0 * self.dt_file_s

    @property
    def steps(self) -> int:
        """Simulation samples at 10 Hz from the start to ``t_end_s`` (both included)."""
        return int(math.floor((self.t_end_s - self.t0_s) / DT_S + 1e-6)) + 1

    def file_step(self, i: int) -> float:
        """The file time step (possibly fractional) of simulation sample ``i``."""
        return self.k0 + i * DT_S / self.dt_file_s

    def reached(self, k: int, state: np.ndarray) -> bool:
        """commonroad-io's goal test of the centre ``state`` [4] at file time step ``k``
        (the orientation as written in the solution: unwrapped from the initial one)."""
        # lazy: commonroad-io takes ~0.7 s to import; only CommonRoad I/O needs it
        from commonroad.scenario.state import KSState

        st = KSState(time_step=int(k), position=np.asarray(state[:2], float),
                     orientation=float(state[2]), velocity=float(state[3]), steering_angle=0.0)
        return bool(self.pp.goal.is_reached(st))


def prepare(cr: ScenarioInput, pid: int, vehicle: VehicleParams,
            max_duration_s: float = MAX_DURATION_S) -> Problem:
    """Ego, route, goal and time limits of planning problem ``pid`` (see module docstring).

    Raises:
        SolveInputError: no route along the lanelet graph from the ego to the goal.
    """
    pp = cr.problems.planning_problem_dict[pid]
    st = pp.initial_state
    dt = cr.time_base.true_s
    x, y = (float(v) for v in np.asarray(st.position, float)[:2])
    h, v = float(st.orientation), float(st.velocity)
    accel0 = float(getattr(st, "acceleration", 0.0) or 0.0)
    yaw_rate = float(getattr(st, "yaw_rate", 0.0) or 0.0)
    steer0 = math.atan(vehicle.wheelbase_m * yaw_rate / v) if abs(v) > 1.0 else 0.0
    accel0 = float(np.clip(accel0, -vehicle.max_decel_mps2, vehicle.max_accel_mps2))
    steer0 = float(np.clip(steer0, -vehicle.max_steer_rad, vehicle.max_steer_rad))
    k0 = int(st.time_step)
    geoms = tuple(goal_geometries(pp.goal))
    road = cr.map
    start = _start_lanes(road, np.array([x, y]), h)
    goal_lanes = _goal_lanes(road, pp.goal, geoms)
    if goal_lanes:
        path = _shortest_route(road, start, set(goal_lanes))
        if path is None:
            raise SolveInputError(cr.path, f"planning problem {pid}: no route along the lanelet "
                                           f"graph from lanelet(s) {sorted(start)} to the goal "
                                           f"lanelet(s) {sorted(goal_lanes)}")
    else:
        path = [min(start, key=lambda i: road.lanes[i].heading_error((x, y), h))]
    route = tuple(extend_ahead(road, list(path), ROUTE_AHEAD_M if goal_lanes else 400.0))
    reference = _reference(road, path, np.array([x, y]), geoms) if goal_lanes else np.zeros((0, 2))
    t_end, limit = _time_limit(cr, pp, k0 * dt, dt, max_duration_s)
    starts = [s.time_step.start * dt for s in pp.goal.state_list
              if getattr(s, "time_step", None) is not None]
    vel: list[Any] = [getattr(s, "velocity", None) for s in pp.goal.state_list]
    stop_ok = any(iv is None or iv.contains(0.0) for iv in vel)
    vmax = None if any(iv is None for iv in vel) else max(float(iv.end) for iv in vel)
    vmin = None if any(iv is None for iv in vel) else min(float(iv.start) for iv in vel)
    return Problem(id=int(pid), pp=pp, initial=np.array([x, y, h, v]), accel0=accel0,
                   steer0=steer0, k0=k0, dt_file_s=dt, route=route, goal_lanes=tuple(goal_lanes),
                   reference=reference, goal_geoms=geoms, t_end_s=t_end, time_limit=limit,
                   stop_in_goal=stop_ok,
                   goal_start_s=min(starts) if len(starts) == len(pp.goal.state_list) else None,
                   goal_speed_max=vmax, goal_speed_min=vmin)


def _time_limit(cr: ScenarioInput, pp, t0: float, dt: float, cap_s: float) -> tuple[float, str]:
    """When the time runs out: the goal's time interval end, the end of the obstacles' log,
    or ``cap_s`` after the start, whichever comes first."""
    cands = [(t0 + cap_s, f"the {cap_s:g} s cap (--max-duration)")]
    ends = [s.time_step.end for s in pp.goal.state_list
            if getattr(s, "time_step", None) is not None]
    if ends and len(ends) == len(pp.goal.state_list):
        cands.append((max(ends) * dt, f"the goal's time interval end (step {max(ends)})"))
    if cr.obstacles.last_time_s is not None and cr.obstacles.last_time_s > t0:
        step = round(cr.obstacles.last_time_s / dt)
        cands.append((cr.obstacles.last_time_s, f"the end of the obstacles' log (step {step})"))
    t_end, why = min(cands, key=lambda c: c[0])
    return max(t_end, t0), why


def _start_lanes(road: Map, xy: np.ndarray, heading: float) -> list[int]:
    """Lanelets under the ego whose direction is within 90 deg of its heading (else the
    nearest lanelet)."""
    here = [i for i in map_index.lanes_at(road, xy)
            if road.lanes[i].heading_error(xy, heading) < np.pi / 2]
    return here or [map_index.nearest_lane(road, xy)]


def _goal_lanes(road: Map, goal, geoms) -> list[int]:
    """Lanelets of the goal: listed by the file (``lanelets_of_goal_position``), else those
    whose centre line passes through a goal position (else whose area overlaps it)."""
    listed = getattr(goal, "lanelets_of_goal_position", None) or {}
    out = {int(i) for ids in listed.values() for i in ids if int(i) in road.lanes}
    if out:
        return sorted(out)
    tree, ids = map_index.lane_tree(road)
    for g in geoms:
        if g is None:
            continue
        touch = [ids[int(k)] for k in tree.query(g, predicate="intersects")]
        through = [i for i in touch if shapely.LineString(road.lanes[i].centerline).intersects(g)]
        out |= set(through or touch)
    return sorted(out)


def _shortest_route(road: Map, start: list[int], goal: set[int]) -> list[int] | None:
    """Dijkstra over successors (cost: lane length) and same-direction neighbours (cost
    :data:`LANE_CHANGE_COST_M` + 1 % of the cost so far, so that of two equal routes the one
    changing lanes earlier wins); the lane sequence to the nearest goal lanelet, or None."""
    heap: list[tuple[float, int, tuple[int, ...]]] = [(0.0, lid, (lid,)) for lid in start]
    heapq.heapify(heap)
    seen: set[int] = set()
    nxt: int | None
    while heap:
        cost, lid, path = heapq.heappop(heap)
        if lid in goal:
            return list(path)
        if lid in seen:
            continue
        seen.add(lid)
        ln = road.lanes[lid]
        for nxt in ln.successors:
            if nxt in road.lanes and nxt not in seen:
                heapq.heappush(heap, (cost + ln.length_m, nxt, path + (nxt,)))
        for nxt in (ln.adjacent_left, ln.adjacent_right):
            if nxt is not None and nxt in road.lanes and nxt not in seen:
                # + a little per metre already driven: of equal routes, change lanes early
                heapq.heappush(heap, (cost * 1.01 + LANE_CHANGE_COST_M, nxt, path + (nxt,)))
    return None


def _reference(road: Map, path: list[int], xy: np.ndarray, geoms) -> np.ndarray:
    """Route centre line [P, 2] from the ego's projection to where it first enters a goal
    position (a lane change switches lanes at the current arc position)."""
    pts: list[np.ndarray] = []
    cur, prev = np.asarray(xy, float), None
    for k, lid in enumerate(path):
        c = road.lanes[lid].centerline
        line = shapely.LineString(c)
        follows = prev is not None and lid in road.lanes[prev].successors
        s0 = 0.0 if follows else line.project(shapely.Point(*cur))  # first lane / lane change
        nxt = path[k + 1] if k + 1 < len(path) else None
        if nxt is not None and nxt not in road.lanes[lid].successors:
            seg = np.array([line.interpolate(s0).coords[0]])  # change lanes right here
        else:
            seg = np.array([line.interpolate(s).coords[0]
                            for s in np.arange(s0, line.length, 1.0)] + [c[-1]])
        pts.append(seg)
        cur, prev = seg[-1], lid
    ref = np.concatenate(pts, 0) if pts else np.asarray(xy, float)[None]
    goal = shapely.union_all([g for g in geoms if g is not None])
    inside = shapely.contains_xy(goal, ref[:, 0], ref[:, 1])
    if inside.any():
        ref = ref[: int(np.argmax(inside)) + 1]
    return ref


def build_scene(cr: ScenarioInput, prob: Problem, vehicle: VehicleParams,
                extra_agents: Tracks | None = None, horizon: int = 80) -> Scene:
    """The Scene at the start: ego history (constant-velocity extrapolation), agents over
    the whole simulated span (+ the planning horizon), the route."""
    h = HISTORY_STEPS
    cols = h + prob.steps + horizon + 1
    agents = cr.agents(prob.t0_s, cols, first_column=h)
    if extra_agents is not None and extra_agents.num_agents:
        agents = Tracks.concat([agents, extra_agents.window(0, cols)])
    x, y, psi, v = prob.initial
    back = (np.arange(h + 1) - h) * DT_S  # -2 s .. 0
    ex = np.zeros((1, cols))
    ego = Tracks(ids=np.array([-1]), x=ex.copy(), y=ex.copy(), heading=ex.copy(),
                 speed=ex.copy(), vx=ex.copy(), vy=ex.copy(),
                 length=np.array([vehicle.length_m]), width=np.array([vehicle.width_m]),
                 agent_type=np.zeros(1, np.int8), valid=np.zeros((1, cols), bool),
                 dt_s=DT_S, t0_s=prob.t0_s - h * DT_S)
    ego.x[0, :h + 1] = x + v * np.cos(psi) * back
    ego.y[0, :h + 1] = y + v * np.sin(psi) * back
    ego.heading[0, :h + 1] = wrap_angle(psi)
    ego.speed[0, :h + 1] = v
    ego.vx[0, :h + 1], ego.vy[0, :h + 1] = v * np.cos(psi), v * np.sin(psi)
    ego.valid[0, :h + 1] = True
    goal_xy = prob.reference[-1].copy() if len(prob.reference) else None
    return Scene(map=cr.map, agents=agents, ego=ego, current=h, route=prob.route,
                 goal_xy=goal_xy, vehicle=vehicle, name=f"{cr.benchmark_id}/pp{prob.id}",
                 dataset=cr.dataset)


def why_not_reached(prob: Problem, steps: np.ndarray, states: np.ndarray) -> str:
    """One line on why no state reached the goal: per goal state, the requirement that failed
    where the trajectory came closest (``states`` [K, >=4] centre x, y, unwrapped heading,
    speed at file steps ``steps``)."""
    reasons = []
    for k, gs in enumerate(prob.pp.goal.state_list):
        geom = prob.goal_geoms[k]
        ok = np.ones(len(steps), bool)
        if geom is not None:
            inside = shapely.contains_xy(geom, states[:, 0], states[:, 1])
            if not inside.any():
                d = shapely.distance(geom, shapely.points(states[:, :2]))
                j = int(np.argmin(d))
                reasons.append(f"never inside goal position {k} (closest {d[j]:.1f} m at step "
                               f"{int(steps[j])})")
                continue
            ok &= inside
        for name, col in (("velocity", 3), ("orientation", 2)):
            iv = getattr(gs, name, None)
            if iv is None:
                continue
            good = np.array([bool(iv.contains(float(v))) for v in states[:, col]])
            if not (ok & good).any():
                seen = states[ok, col]
                reasons.append(f"goal {k}: {name} {seen.min():.2f}..{seen.max():.2f} where it "
                               f"could count, outside [{float(iv.start):.2f}, {float(iv.end):.2f}]")
                break
            ok &= good
        else:
            ts = getattr(gs, "time_step", None)
            if ts is not None and not any(ts.contains(int(s)) for s in steps[ok]):
                reasons.append(f"goal {k}: met at steps {int(steps[ok].min())}.."
                               f"{int(steps[ok].max())}, outside its time interval "
                               f"[{ts.start}, {ts.end}]")
    return "; ".join(reasons) or "no goal state was met"

"""Closed loop of one planning problem: plan, track, move the KS model, replay, stop at the goal.

The protocol of :func:`diffusearch.sim.simulator.simulate` (10 Hz; the planner sees 2 s of
executed history and the obstacles as logged; the nuPlan LQR tracker turns its plan into
commands; the obstacles are replayed from the scenario) with the differences a CommonRoad
problem needs:

* the ego moves by CommonRoad's kinematic single-track (KS) model of the stated vehicle type
  (:class:`KSPlant`: the checker's own dynamics and integrator) instead of the tracker's
  forward-Euler bicycle, with one constant input (steering rate, acceleration) per solution
  step: every 0.1 s on a 0.1 s scenario; on a 0.2 s / 0.5 s scenario the planner is called
  every 0.2 s / 0.5 s and the input is the mean of the tracker's commands over that period.
  A solution step is then one constant-input KS step, which is what the feasibility checker
  reconstructs. (The Euler step ``x += v cos(psi) dt`` with the speed at the start of the step
  is off by ``a dt^2 / 2`` per 0.1 s from the integrated motion: beyond the checker's 2 cm at
  |a| > 4 m/s^2 on a 0.1 s grid, |a| > 2 m/s^2 on 0.2 s, |a| > 0.7 m/s^2 on 0.5 s; and a
  0.5 s step of five different 0.1 s inputs is not one constant input);
* the run stops at the first solution state (a state on the scenario's time grid) that
  commonroad-io's ``GoalRegion.is_reached`` accepts, or when the time runs out
  (:attr:`Problem.t_end_s`); there is no recorded ego to run out of;
* the actuators start from the problem's initial state (its acceleration; steering from its
  yaw rate, else 0, which is what CommonRoad's KS model assumes), not from a log;
* the planner's view is made goal-aware (metrics and checker keep the real scene): within
  braking distance of a goal whose velocity interval ends below the speed limit, the goal
  lanelets' limit is lowered to it; a goal that must be crossed moving (its velocity interval
  excludes 0, and its lowest velocity is within the speed limit) on a route that ends the map
  gets a virtual straight lane past the map's end, so the planner does not brake for the end of
  the road before the goal (until the ego has missed the goal: then the real road applies
  again); before the goal's time interval opens, when the goal allows standing still, a
  virtual stopped obstacle just past the goal region makes the planner stop inside it and wait
  (otherwise the ego follows the lane).
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from typing import Any, cast

import numpy as np
import shapely

from diffusearch.commonroad_io.problem import Problem
from diffusearch.sim.agents import make_agents
from diffusearch.sim.simulator import (
    _blas_one_thread,
    _Buffer,
    _check_plan,
    _fit_horizon,
    seed_global_rngs,
    observe,
)
from diffusearch.tracker import track
from diffusearch.types import DT_S, AgentType, Lane, Map, Rollout, Scene, Tracks

GOAL_SPEED_MARGIN = 0.95  # planners aim at this fraction of the goal's largest velocity
COMFORT_DECEL_MPS2 = 2.0  # braking distance used to decide when the goal speed applies
EXTENSION_M = 200.0  # virtual lane past the end of the map, for goals crossed moving
PASSED_M = 2.0  # the ego came this close to the goal and is farther again: it missed it


@dataclass(frozen=True)
class LoopResult:
    """A finished closed loop of one planning problem.

    Attributes:
        rollout: the run (index 0 = the initial state), scored by :mod:`diffusearch.metrics`.
        heading_unwrapped: [T] ego heading continuous from the initial orientation [rad].
        goal_step: file time step whose state reached the goal (None: not reached).
        goal_sample: simulation sample at or after that step (None: not reached).
        early_stop: whether the virtual stop before the goal time interval was used.
    """

    rollout: Rollout
    heading_unwrapped: np.ndarray
    goal_step: int | None
    goal_sample: int | None
    early_stop: bool


def _interp_state(a: np.ndarray, b: np.ndarray, u: float) -> np.ndarray:
    """Linear interpolation of two states [4] (heading already unwrapped)."""
    return (1 - u) * a + u * b


class _GoalView:
    """Turns the planner's observation goal-aware (see the module docstring)."""

    def __init__(self, prob: Problem, scene: Scene):
        self.prob = prob
        self.ref = prob.reference
        geoms = [g for g in prob.goal_geoms if g is not None]
        self.goal = shapely.union_all(geoms) if geoms else None
        limits = [scene.map.lanes[i].speed_limit_mps or np.inf for i in prob.goal_lanes]
        legal = prob.goal_speed_min is None or prob.goal_speed_min <= max(limits, default=np.inf)
        far, route = _extended(scene.map, scene.route) if (
            not prob.stop_in_goal and legal and self.goal is not None) else (None, scene.route)
        self.route = route
        self.far = far
        self.near = _capped(far or scene.map, prob)
        wait = prob.goal_start_s is not None and prob.goal_start_s > prob.t0_s + 1e-9
        self.stop_box = self._stop_box(scene) if (prob.stop_in_goal and wait
                                                  and self.goal is not None) else None
        self.used_stop = False
        self.near_goal = self.passed = False

    def _stop_box(self, scene: Scene) -> np.ndarray | None:
        """Box (x, y, heading, length, width) 1 m past the goal along the route."""
        lanes = [scene.map.lanes[i] for i in scene.route]
        if not lanes:
            return None
        line = np.concatenate([ln.centerline for ln in lanes], 0)
        inside = shapely.contains_xy(self.goal, line[:, 0], line[:, 1])
        if not inside.any():
            return None
        last = len(inside) - 1 - int(np.argmax(inside[::-1]))
        j = min(last + 1, len(line) - 1)
        d = line[j] - line[max(j - 1, 0)]
        h = math.atan2(d[1], d[0])
        p = line[last] + 1.0 * np.array([math.cos(h), math.sin(h)])
        return np.array([p[0], p[1], h, 1.0, 3.0])

    def __call__(self, obs: Scene, t_s: float, state: np.ndarray) -> Scene:
        kw: dict[str, Any] = {}
        if self.goal is not None and not self.passed:  # passed: within 2 m once, now beyond
            d = float(self.goal.distance(shapely.Point(float(state[0]), float(state[1]))))
            self.near_goal |= d <= PASSED_M
            self.passed = self.near_goal and d > PASSED_M
        if self.passed:  # it missed the goal: the real road (and its end) again
            return self._stop(obs, t_s, kw)
        if self.far is not None:
            kw["map"], kw["route"] = self.far, self.route
        if self.near is not None and len(self.ref):
            gap = float(np.hypot(*(self.ref[-1] - state[:2])))
            if gap <= state[3] ** 2 / (2 * COMFORT_DECEL_MPS2) + 10.0:
                kw["map"], kw["route"] = self.near, self.route
        return self._stop(obs, t_s, kw)

    def _stop(self, obs: Scene, t_s: float, kw: dict) -> Scene:
        """Add the virtual stop before the goal's time interval opens; apply ``kw``."""
        # (a stop box is made only when goal_start_s is not None)
        if self.stop_box is not None and t_s < cast(float, self.prob.goal_start_s) - 1e-9:
            kw["agents"] = _with_static(obs.agents, self.stop_box)
            self.used_stop = True
        return dataclasses.replace(obs, **kw) if kw else obs


def _capped(road: Map, prob: Problem) -> Map | None:
    """``road`` with the goal lanelets' speed limit lowered to the goal's largest velocity
    (x :data:`GOAL_SPEED_MARGIN`), or None when no limit is above it."""
    vmax = prob.goal_speed_max
    if vmax is None or not prob.goal_lanes:
        return None
    cap = max(GOAL_SPEED_MARGIN * vmax, 0.5)
    lanes = dict(road.lanes)
    changed = False
    for lid in prob.goal_lanes:
        ln = lanes[lid]
        if ln.speed_limit_mps is None or ln.speed_limit_mps > cap:
            lanes[lid] = dataclasses.replace(ln, speed_limit_mps=cap)
            changed = True
    return Map(lanes=lanes, drivable_area=road.drivable_area, name=road.name) if changed else None


def _extended(road: Map, route: tuple[int, ...]) -> tuple[Map | None, tuple[int, ...]]:
    """``road`` with a straight lane of :data:`EXTENSION_M` continuing the route's last lanelet
    when it ends the map (planners brake for the end of the mapped lanes; a goal that must be
    crossed moving sits before it), and the route through it; (None, route) otherwise."""
    if not route or road.lanes[route[-1]].successors:
        return None, route
    last = road.lanes[route[-1]]
    d = last.centerline[-1] - last.centerline[-2]
    d = d / max(float(np.hypot(*d)), 1e-9)
    s = np.arange(0.0, EXTENSION_M + 1e-9, 5.0)[:, None]
    new_id = max(road.lanes) + 1
    ext = Lane(id=new_id, centerline=last.centerline[-1] + s * d, left=last.left[-1] + s * d,
               right=last.right[-1] + s * d, predecessors=(last.id,),
               speed_limit_mps=last.speed_limit_mps)
    lanes = dict(road.lanes)
    lanes[last.id] = dataclasses.replace(last, successors=last.successors + (new_id,))
    lanes[new_id] = ext
    area = shapely.union_all([road.drivable_area, ext.polygon().buffer(0.02)])
    return Map(lanes=lanes, drivable_area=area, name=road.name), tuple(route) + (new_id,)


def _with_static(agents: Tracks, box: np.ndarray) -> Tracks:
    """``agents`` plus one static box valid at every column."""
    t = agents.num_steps
    one = Tracks(ids=np.array([-99]), x=np.full((1, t), box[0]), y=np.full((1, t), box[1]),
                 heading=np.full((1, t), box[2]), speed=np.zeros((1, t)), vx=np.zeros((1, t)),
                 vy=np.zeros((1, t)), length=np.array([box[3]]), width=np.array([box[4]]),
                 agent_type=np.array([int(AgentType.STATIC)], np.int8),
                 valid=np.ones((1, t), bool), dt_s=agents.dt_s, t0_s=agents.t0_s)
    return Tracks.concat([agents, one]) if agents.num_agents else one


class KSPlant:
    """The ego's motion: CommonRoad's kinematic single-track model of the stated vehicle type
    (``vehiclemodels.vehicle_dynamics_ks`` integrated by ``odeint``, the very model and
    integration the solution checker uses), driven by a constant (steering rate, acceleration)
    per control period. State kept as the checker's array (rear axle x, y, steering angle,
    velocity, yaw)."""

    def __init__(self, vehicle_type: str, state: np.ndarray, steer0: float, rear_offset_m: float):
        # lazy: commonroad-io takes ~0.7 s to import; only CommonRoad I/O needs it
        from commonroad.common.solution import VehicleType
        # lazy: drivability checker, only for CommonRoad checks
        from commonroad_dc.feasibility.vehicle_dynamics import VehicleDynamics

        self.dyn = VehicleDynamics.KS(VehicleType[vehicle_type])
        self.b = float(self.dyn.parameters.b)
        if abs(self.b - rear_offset_m) > 1e-6:
            raise ValueError(f"KSPlant: the vehicle's rear-axle offset {rear_offset_m} differs "
                             f"from {vehicle_type}'s b = {self.b}")
        x, y, psi, v = (float(c) for c in state)
        self.x = np.array([x - self.b * math.cos(psi), y - self.b * math.sin(psi), steer0, v, psi])

    def clip(self, rate: float, accel: float) -> np.ndarray:
        """The input within the model's bounds and its friction circle."""
        lb, ub = self.dyn.input_bounds.lb, self.dyn.input_bounds.ub
        u = np.array([np.clip(rate, lb[0], ub[0]), np.clip(accel, lb[1], ub[1])])
        for _ in range(20):
            if not self.dyn.violates_friction_circle(self.x, u):
                break
            u[1] *= 0.8
        return u

    def step(self, u: np.ndarray, dt_s: float) -> None:
        self.x = self.dyn.forward_simulation(self.x, u, dt_s, throw=True)

    @property
    def centre_state(self) -> np.ndarray:
        """(x, y, heading, speed) of the box centre."""
        rx, ry, _, v, psi = self.x
        return np.array([rx + self.b * math.cos(psi), ry + self.b * math.sin(psi), psi, v])

    @property
    def steering(self) -> float:
        return float(self.x[2])


def control_period(dt_file_s: float) -> int:
    """10 Hz samples per solution step when the scenario's step is a multiple of 0.1 s, else 1."""
    m = dt_file_s / DT_S
    return max(int(round(m)), 1) if abs(m - round(m)) < 1e-6 else 1


def run(scene: Scene, prob: Problem, planner, planner_name: str, vehicle_type: str,
        seed: int = 0, horizon: int = 80, reseed_global_rngs: bool = True) -> LoopResult:
    """Closed loop of ``planner`` on ``scene`` for ``prob`` (see the module docstring).

    ``reseed_global_rngs``: as in :func:`diffusearch.sim.simulator.simulate` (python's, numpy's
    and torch's global generators seeded before every planning call; False leaves them)."""
    with _blas_one_thread():
        return _run(scene, prob, planner, planner_name, vehicle_type, seed, horizon,
                    reseed_global_rngs)


def _run(scene, prob, planner, planner_name, vehicle_type, seed, horizon,
         reseed_global_rngs) -> LoopResult:
    scene.validate()
    steps = prob.steps
    c, veh = scene.current, scene.vehicle
    hold = control_period(prob.dt_file_s)
    buf = _Buffer(scene, steps, horizon)
    world = make_agents("log", scene, steps, seed)
    view = _GoalView(prob, scene)
    plant = KSPlant(vehicle_type, prob.initial, prob.steer0, veh.rear_axle_to_center_m)
    ego, unwrapped = np.zeros((steps, 4)), np.zeros(steps)
    acc, steer = np.zeros(steps), np.zeros(steps)
    plans = np.zeros((steps, horizon, 4), np.float32)
    runtime = np.zeros(steps)
    state = np.asarray(prob.initial, np.float64).copy()
    a0 = prob.accel0
    u = np.zeros(2)
    ego_lw = (veh.length_m, veh.width_m)
    goal_step = goal_sample = None
    n = steps
    t_start = time.perf_counter()
    for i in range(steps):
        ego[i], steer[i] = state, plant.steering
        unwrapped[i] = prob.initial[2] if i == 0 else (
            unwrapped[i - 1] + (state[2] - ego[i - 1, 2] + np.pi) % (2 * np.pi) - np.pi)
        buf.set_ego(c + i, state)
        buf.set_agents(c + i, world.states(i))
        if i > 0:
            goal_step = _goal_check(prob, i, ego, unwrapped)
            if goal_step is not None:
                goal_sample, n = i, i + 1
                plans[i], acc[i] = plans[i - 1], u[1]
                break
        if i % hold == 0:  # a control period starts: plan, and fix its input
            obs = view(observe(scene, buf, c + i, horizon=horizon), prob.t0_s + i * DT_S, state)
            if reseed_global_rngs:
                seed_global_rngs(seed * 100003 + i)
            t0 = time.perf_counter()
            plan = planner.plan(obs)
            runtime[i] = time.perf_counter() - t0
            traj = _check_plan(plan, scene.name, i)
            plans[i] = _fit_horizon(traj, horizon)
            res = track(state[None], traj[None], veh, steps=hold, dt_s=DT_S,
                        accel0=np.array([a0]), steer0=np.array([plant.steering]))
            # the constant input closest to the tracker's commands over the period
            u = plant.clip(float(np.mean(res.steer_rate[0])), float(np.mean(res.accel[0])))
            a0 = float(u[1])  # the actuator state is the acceleration actually applied
        else:
            plans[i] = plans[i - 1]
        acc[i] = u[1]
        if i == steps - 1:
            break
        plant.step(u, DT_S)
        world.step(i, state, ego_lw)
        state = plant.centre_state
    wall = time.perf_counter() - t_start
    ref = prob.reference
    if len(ref):
        pick = np.linspace(0, len(ref) - 1, n).round().astype(int)
        expert = np.c_[ref[pick], np.zeros((n, 2))]
        expert_valid = np.ones(n, bool)
    else:
        expert, expert_valid = np.zeros((n, 4)), np.zeros(n, bool)
    info = {"planner": planner_name, "agents": "log", "seed": int(seed), "steps": int(n),
            "duration_s": float((n - 1) * DT_S), "start_step": int(prob.k0),
            "planner_runtime_s": runtime[:n].tolist(), "sim_wall_s": float(wall),
            "expert": "route to the goal" if len(ref) else "none (goal without a position)",
            **world.info}
    ro = Rollout(scene_name=scene.name, dataset=scene.dataset, map=scene.map, vehicle=veh,
                 ego=ego[:n], ego_accel=acc[:n], ego_steer=steer[:n],
                 agents=buf.agents.window(c, c + n), expert=expert, expert_valid=expert_valid,
                 route=tuple(scene.route), dt_s=DT_S, plans=plans[:n], info=info)
    return LoopResult(rollout=ro, heading_unwrapped=unwrapped[:n], goal_step=goal_step,
                      goal_sample=goal_sample, early_stop=view.used_stop)


def _goal_check(prob: Problem, i: int, ego: np.ndarray, unwrapped: np.ndarray) -> int | None:
    """The first file step in (sample i-1, sample i] whose (interpolated) state reaches the
    goal, or None."""
    f0, f1 = prob.file_step(i - 1), prob.file_step(i)
    for k in range(int(math.floor(f0 + 1e-6)) + 1, int(math.floor(f1 + 1e-6)) + 1):
        u = min(max((k - f0) / (f1 - f0), 0.0), 1.0)
        a = np.r_[ego[i - 1, :2], unwrapped[i - 1], ego[i - 1, 3]]
        b = np.r_[ego[i, :2], unwrapped[i], ego[i, 3]]
        if prob.reached(k, _interp_state(a, b, u)):
            return k
    return None

"""commonroad-reactive-planner (sampling-based Frenet planner, v2025.1) as a closed-loop peer.

It replans every step from the current :class:`~diffusearch.types.Scene`. Its reference path is
the centre line of the ego's route (our scene's route, extended straight at both ends, or the
planner raises a projection-domain error near the route's end), set through our own
``CoordinateSystem(..., clcs_params=CLCSParams())``. Other agents are predicted at constant
velocity (the peer gets no more than our planners). ``plan()`` of the peer returns a tuple
(cartesian trajectory, longitudinal list, lateral list) or None; on None we brake.
Single-process mode (faster on 2 cores).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import Any, cast

import numpy as np
import shapely

from diffusearch import map_index
from diffusearch.peers import bridge
from diffusearch.types import HORIZON_STEPS, Map, Plan, Scene


@dataclass(frozen=True)
class ReactiveConfig:
    """Settings of the wrapped planner."""

    planning_steps: int = 60  # its own horizon at 0.1 s (then extended to 8 s at constant speed)
    extend_m: float = 80.0  # straight extension of the reference path at both ends [m]
    sampling_levels: int = 4
    d_min_m: float = -3.0
    d_max_m: float = 3.0
    speed_limit_fraction: float = 1.0  # desired speed = fraction x route speed limit
    route_end_decel_mps2: float = 1.5  # desired speed <= sqrt(2 b d) before the mapped route ends
    route_end_margin_m: float = 5.0  # stop this far before the end of the mapped route [m]


def _route_reference(scene: Scene, extend_m: float) -> np.ndarray:
    """Route centre polyline ``[P, 2]``, deduplicated and extended straight at both ends."""
    lanes = scene.map.lanes
    route = [lid for lid in scene.route if lid in lanes]
    if not route:
        cur = map_index.lanes_at(scene.map, scene.ego_state[:2])
        if not cur:
            raise ValueError(f"Scene({scene.name}): ego has no route and is on no lane")
        route = cur[:1]
    pts = np.concatenate([lanes[i].centerline for i in route], axis=0)
    keep = np.r_[True, np.hypot(*np.diff(pts, axis=0).T) > 0.1]
    pts = pts[keep]
    d0 = pts[0] - pts[1]
    d1 = pts[-1] - pts[-2]
    d0, d1 = d0 / np.linalg.norm(d0), d1 / np.linalg.norm(d1)
    head = pts[0] + np.linspace(extend_m, 0, 9)[:-1, None] * d0
    tail = pts[-1] + np.linspace(0, extend_m, 9)[1:, None] * d1
    return np.vstack([head, pts, tail])


def _remaining_route_m(scene: Scene) -> float:
    """Arc length from the ego's projection to the end of the mapped route [m] (inf: no route)."""
    lanes = [scene.map.lanes[i] for i in scene.route if i in scene.map.lanes]
    if not lanes:
        return float("inf")
    line = shapely.LineString(np.concatenate([ln.centerline for ln in lanes], axis=0))
    return float(line.length - line.project(shapely.Point(*scene.ego_state[:2])))


def _speed_limit(scene: Scene) -> float:
    lims = [scene.map.lanes[i].speed_limit_mps for i in scene.route
            if i in scene.map.lanes and scene.map.lanes[i].speed_limit_mps]
    return float(cast(float, lims[0])) if lims else max(float(scene.ego_state[3]), 10.0)


class ReactivePlannerPeer:
    """Wraps ``commonroad_rp.ReactivePlanner``; ``plan(scene) -> Plan`` like our planners."""

    name = "reactive_planner"

    def __init__(self, config: ReactiveConfig = ReactiveConfig()):
        self.config = config
        self._planner: Any = None  # a commonroad_rp ReactivePlanner (the peers extra)
        self._map_key: Map | None = None
        self._co_cache: dict = {}
        logging.getLogger("commonroad_rp").setLevel(logging.ERROR)
        logging.getLogger("reactive_planner").setLevel(logging.ERROR)

    # 1. one planner per map (its construction builds the road-boundary collision object)
    def _ensure_planner(self, scene: Scene):
        # lazy: drivability checker, only for CommonRoad checks
        from commonroad_dc.boundary.boundary import create_road_boundary_obstacle
        from commonroad_rp.reactive_planner import ReactivePlanner  # lazy: the peers extra
        from commonroad_rp.utility.config import ReactivePlannerConfiguration

        if self._planner is not None and self._map_key is scene.map:
            return
        cfg = ReactivePlannerConfiguration()
        cfg.planning.dt = scene.dt_s
        cfg.planning.time_steps_computation = self.config.planning_steps
        cfg.planning.__post_init__()
        cfg.sampling.num_sampling_levels = self.config.sampling_levels
        cfg.sampling.d_min, cfg.sampling.d_max = self.config.d_min_m, self.config.d_max_m
        cfg.debug.multiproc = False
        cfg.debug.logging_level = "ERROR"
        cfg.vehicle.length, cfg.vehicle.width = scene.vehicle.length_m, scene.vehicle.width_m
        cfg.scenario = bridge.road_scenario(scene.map, scene.dt_s)
        cfg.planning_problem = None
        self._road_boundary = create_road_boundary_obstacle(cfg.scenario)[1]
        self._planner = ReactivePlanner(cfg)
        self._map_key = scene.map
        self._co_cache = {}

    def _coordinate_system(self, scene: Scene):
        from commonroad_clcs.config import CLCSParams  # lazy: the peers extra
        from commonroad_rp.utility.utils_coordinate_system import CoordinateSystem

        key = tuple(scene.route)
        if key not in self._co_cache:
            ref = _route_reference(scene, self.config.extend_m)
            self._co_cache[key] = CoordinateSystem(ref, clcs_params=CLCSParams())
        return self._co_cache[key]

    # 2. collision checker: road boundary + constant-velocity predictions of the agents
    def _collision_checker(self, scene: Scene, steps: int):
        # lazy: drivability checker, only for CommonRoad checks
        import commonroad_dc.pycrcc as pycrcc

        cc = pycrcc.CollisionChecker()
        cc.add_collision_object(self._road_boundary)
        a = scene.agents
        k = scene.current
        vis = np.flatnonzero(a.valid[:, k]) if a.num_agents else np.zeros(0, int)
        if vis.size:
            tt = np.arange(steps + 1) * scene.dt_s
            x = a.x[vis, k, None] + a.vx[vis, k, None] * tt
            y = a.y[vis, k, None] + a.vy[vis, k, None] * tt
            h = np.broadcast_to(a.heading[vis, k, None], x.shape)
            boxes = np.stack([x, y, h, np.broadcast_to(a.length[vis, None], x.shape),
                              np.broadcast_to(a.width[vis, None], x.shape)], -1)
            for b in boxes:
                for tvo in bridge.time_variant(b, start_step=0):
                    cc.add_collision_object(tvo)
        return cc

    def plan(self, scene: Scene) -> Plan:
        """3. set the initial state, 4. plan, 5. convert (rear axle -> centre, extend to 8 s).

        ``time_s`` is the call's wall time; ``extras``: ``failed`` (the peer raised or found
        no trajectory: the plan brakes) and ``message``."""
        from commonroad_rp.state import ReactivePlannerState  # lazy: the peers extra

        t0 = time.perf_counter()
        self._ensure_planner(scene)
        p = self._planner
        s = scene.ego_state
        hist = scene.ego_history(2)
        yaw_rate = float(np.angle(np.exp(1j * (hist[-1, 2] - hist[-2, 2]))) / scene.dt_s)
        acc = float((hist[-1, 3] - hist[-2, 3]) / scene.dt_s)
        wb = p.vehicle_params.wheelbase
        steer = float(np.arctan(wb * yaw_rate / max(abs(s[3]), 0.5)))
        off = p.vehicle_params.wb_rear_axle
        rear = s[:2] - off * np.array([np.cos(s[2]), np.sin(s[2])])
        x0 = ReactivePlannerState(time_step=0, position=rear, steering_angle=steer,
                                  velocity=float(max(s[3], 0.0)), orientation=float(s[2]),
                                  acceleration=acc, yaw_rate=yaw_rate)
        failed, message = False, ""
        try:
            p.reset(initial_state_cart=x0, initial_state_curv=None,
                    collision_checker=self._collision_checker(scene, self.config.planning_steps),
                    coordinate_system=self._coordinate_system(scene))
            # like our baselines, stop where the mapped route ends (the drone maps are small;
            # the straight extension of the reference path is not road)
            room = max(_remaining_route_m(scene) - self.config.route_end_margin_m, 0.0)
            v_des = min(self.config.speed_limit_fraction * _speed_limit(scene),
                        float(np.sqrt(2.0 * self.config.route_end_decel_mps2 * room)))
            # (current_speed == 0 makes the peer read a planning problem, which we do not have)
            p.set_desired_velocity(v_des, current_speed=float(max(s[3], 0.01)))
            result = p.plan()
        except Exception as exc:  # the peer must not break our loop: record and brake
            result, failed, message = None, True, f"{type(exc).__name__}: {exc}"
        if result is None:
            traj = _brake(s, scene.dt_s, scene.vehicle.max_decel_mps2 * 0.5)
            failed = True
            message = message or "reactive planner found no trajectory"
        else:
            sl = result[0].state_list[1:]
            pos = np.array([st.position for st in sl])
            psi = np.array([st.orientation for st in sl])
            v = np.array([st.velocity for st in sl])
            ctr = pos + off * np.c_[np.cos(psi), np.sin(psi)]
            traj = _extend(np.c_[ctr, psi, v], HORIZON_STEPS, scene.dt_s)
        return Plan(initial=traj, trajectory=traj, prediction=None,
                    time_s=time.perf_counter() - t0,
                    extras={"failed": failed, "message": message})


def _extend(traj: np.ndarray, steps: int, dt_s: float) -> np.ndarray:
    """Cut or extend ``[T, 4]`` to ``steps`` at constant speed and heading."""
    if traj.shape[0] >= steps:
        return traj[:steps]
    last = traj[-1]
    k = np.arange(1, steps - traj.shape[0] + 1) * dt_s * max(last[3], 0.0)
    ext = np.c_[last[0] + k * np.cos(last[2]), last[1] + k * np.sin(last[2]),
                np.full(k.size, last[2]), np.full(k.size, last[3])]
    return np.vstack([traj, ext])


def _brake(state: np.ndarray, dt_s: float, decel: float, steps: int = HORIZON_STEPS) -> np.ndarray:
    """Straight braking trajectory ``[steps, 4]`` from ``state``."""
    t = np.arange(1, steps + 1) * dt_s
    v = np.maximum(state[3] - decel * t, 0.0)
    s = np.cumsum(v) * dt_s
    return np.c_[state[0] + s * np.cos(state[2]), state[1] + s * np.sin(state[2]),
                 np.full(steps, state[2]), v]

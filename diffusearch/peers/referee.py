"""commonroad-drivability-checker as an independent referee of a closed-loop rollout.

For a :class:`~diffusearch.types.Rollout` it builds time-varying pycrcc collision objects for the
recorded/simulated agents and the ego's executed boxes, and reports

- the first step at which the ego collides with any agent (``trajectories_collision_dynamic_obstacles``),
- the first step at which the ego box is not enclosed by the road polygons of the lanelet network
  (``trajectories_enclosure_polygons_static``; the enclosure test, not the road-boundary rectangles,
  which miss an ego that drives off the end of the mapped road).

Kinematic feasibility (KS model) is offered as a slower offline check of planner outputs.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from diffusearch import map_index
from diffusearch.peers import bridge
from diffusearch.types import Map, Rollout, VehicleParams


@dataclass(frozen=True)
class RefereeResult:
    """The referee's verdict on one rollout (steps index the rollout's time axis)."""

    first_collision_step: int  # -1: no collision
    first_offroad_step: int  # -1: ego box enclosed by the road at every step
    build_s: float  # time to build the collision objects [s]
    check_s: float  # time of the two queries [s]

    @property
    def collided(self) -> bool:
        return self.first_collision_step >= 0

    @property
    def offroad(self) -> bool:
        return self.first_offroad_step >= 0


def road_polygons(road: Map):
    """pycrcc ShapeGroup of the buffered lane polygons of ``road`` (cached on the map)."""
    # lazy: drivability checker, only for CommonRoad checks
    from commonroad_dc.boundary.boundary import create_road_polygons

    cache = map_index.derived(road)
    if "cr_road_polygons" not in cache:
        sc = bridge.road_scenario(road)
        cache["cr_road_polygons"] = create_road_polygons(
            sc, method="lane_polygons", buffer=True, buf_width=0.05, resample=0, triangulate=False)
    return cache["cr_road_polygons"]


def _ego_boxes(ego: np.ndarray, vehicle: VehicleParams) -> np.ndarray:
    t = ego.shape[0]
    return np.c_[ego[:, :3], np.full(t, vehicle.length_m), np.full(t, vehicle.width_m)]


def referee_rollout(rollout: Rollout) -> RefereeResult:
    """Check a rollout's ego against its agents and its road with the drivability checker."""
    # lazy: drivability checker, only for CommonRoad checks
    from commonroad_dc.collision.trajectory_queries import trajectory_queries as tq

    t0 = time.perf_counter()
    ego_tvo = bridge.time_variant(_ego_boxes(rollout.ego, rollout.vehicle))[0]
    boxes, valid = rollout.agents.boxes(), rollout.agents.valid
    agents = [o for k in range(rollout.agents.num_agents) for o in bridge.time_variant(boxes[k], valid[k])]
    polygons = road_polygons(rollout.map)
    t1 = time.perf_counter()
    hit = tq.trajectories_collision_dynamic_obstacles([ego_tvo], agents, method="fcl")[0] if agents else -1
    off = tq.trajectories_enclosure_polygons_static([ego_tvo], polygons, method="grid", num_cells=32)[0]
    t2 = time.perf_counter()
    return RefereeResult(int(hit), int(off), t1 - t0, t2 - t1)


def kinematic_feasibility(ego: np.ndarray, state0: np.ndarray, vehicle: VehicleParams,
                          dt_s: float = 0.1) -> tuple[bool, int]:
    """Offline KS-model feasibility of a centre-state trajectory ``[T, 4]`` after ``state0 [4]``.

    The steering angle per state is estimated as atan(L * yaw_rate / v). Slow (~0.5 s per 80 steps).
    Returns (feasible, number of feasible transitions).
    """
    # lazy: commonroad-io takes ~0.7 s to import; only CommonRoad I/O needs it
    from commonroad.scenario.state import KSState
    from commonroad.scenario.trajectory import Trajectory
    # lazy: drivability checker, only for CommonRoad checks
    from commonroad_dc.feasibility.feasibility_checker import trajectory_feasibility
    from commonroad_dc.feasibility.vehicle_dynamics import VehicleDynamics
    from commonroad.common.solution import VehicleType

    states = np.vstack([state0[None], ego])
    off = vehicle.rear_axle_to_center_m
    rear = states[:, :2] - off * np.c_[np.cos(states[:, 2]), np.sin(states[:, 2])]
    yaw_rate = np.gradient(np.unwrap(states[:, 2]), dt_s)
    steer = np.arctan(vehicle.wheelbase_m * yaw_rate / np.maximum(np.abs(states[:, 3]), 0.5))
    ks = [KSState(time_step=k, position=rear[k], steering_angle=float(steer[k]),
                  velocity=float(states[k, 3]), orientation=float(states[k, 2]))
          for k in range(states.shape[0])]
    dyn = VehicleDynamics.KS(VehicleType.BMW_320i)
    ok, inputs = trajectory_feasibility(Trajectory(0, ks), dyn, dt_s)
    return bool(ok), len(inputs.state_list) if inputs is not None else 0

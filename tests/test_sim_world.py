"""Tiny hand-built worlds for the simulator tests (a straight two-lane road, logged tracks).

Imported by the other ``test_sim*`` / ``test_benchmark*`` / ``test_baselines`` files.
"""

from __future__ import annotations

import numpy as np
import shapely

from diffusearch.types import AgentType, Lane, Map, Plan, Scene, Tracks, VehicleParams

LANE_W = 3.5


def straight_map(length_m: float = 1000.0, x0: float = -100.0, speed_limit: float = 15.0) -> Map:
    """Two parallel lanes along +x: lane 1 centred at y = 0, lane 2 at y = 3.5."""
    lanes = {}
    xs = np.linspace(x0, x0 + length_m, 101)
    for lid, yc in ((1, 0.0), (2, LANE_W)):
        c = np.stack([xs, np.full_like(xs, yc)], -1)
        lanes[lid] = Lane(id=lid, centerline=c, left=c + [0, LANE_W / 2], right=c - [0, LANE_W / 2],
                          adjacent_left=2 if lid == 1 else None,
                          adjacent_right=1 if lid == 2 else None, speed_limit_mps=speed_limit)
    area = shapely.union_all([ln.polygon() for ln in lanes.values()])
    return Map(lanes=lanes, drivable_area=area, name="straight")


def tracks(states: np.ndarray, valid: np.ndarray | None = None, ids=None, lengths=None,
           widths=None, types=None, dt: float = 0.1) -> Tracks:
    """Tracks from states [N, T, 4]."""
    n, t = states.shape[:2]
    valid = np.ones((n, t), bool) if valid is None else valid
    st = np.where(valid[..., None], states, 0.0)
    return Tracks(ids=np.arange(n) if ids is None else np.asarray(ids),
                  x=st[..., 0], y=st[..., 1], heading=st[..., 2], speed=st[..., 3],
                  vx=st[..., 3] * np.cos(st[..., 2]), vy=st[..., 3] * np.sin(st[..., 2]),
                  length=np.full(n, 4.5) if lengths is None else np.asarray(lengths, float),
                  width=np.full(n, 1.8) if widths is None else np.asarray(widths, float),
                  agent_type=np.full(n, int(AgentType.CAR), np.int8) if types is None
                  else np.asarray(types, np.int8), valid=valid, dt_s=dt)


def const_speed(x0: float, y: float, v: float, steps: int, current: int = 20, dt: float = 0.1):
    """[T, 4] states moving along +x at constant speed, x = x0 at the current step."""
    t = (np.arange(steps) - current) * dt
    return np.stack([x0 + v * t, np.full(steps, y), np.zeros(steps), np.full(steps, v)], -1)


def road_scene(agents: list[np.ndarray], ego_v: float = 10.0, steps: int = 20 + 1 + 230,
               name: str = "road", valid: np.ndarray | None = None) -> Scene:
    """Ego on lane 1 at x = 0 (current step 20) at ``ego_v``; agents from [T, 4] state arrays."""
    ego = tracks(const_speed(0.0, 0.0, ego_v, steps)[None], ids=[-1], lengths=[4.7], widths=[1.9])
    ag = tracks(np.stack(agents), valid=valid, ids=np.arange(len(agents)) + 10) if agents \
        else Tracks.empty(steps)
    return Scene(map=straight_map(), agents=ag, ego=ego, current=20, route=(1,),
                 vehicle=VehicleParams(), name=name, dataset="synthetic")


def busy_scene(name: str = "busy") -> Scene:
    """Ego at 10 m/s; a leader 30 m ahead at 8 m/s, a follower 15 m behind, one in lane 2."""
    n = 20 + 1 + 230
    return road_scene([const_speed(30.0, 0.0, 8.0, n), const_speed(-15.0, 0.0, 10.0, n),
                       const_speed(5.0, LANE_W, 12.0, n)], name=name)


class StopPlanner:
    """Brakes to a standstill where it is (a plan of constant deceleration)."""

    def plan(self, scene: Scene) -> Plan:
        x, y, h, v = scene.ego_state
        t = 0.1 * np.arange(1, 81)
        vv = np.maximum(v - 3.0 * t, 0.0)
        tc = np.minimum(t, v / 3.0)
        s = v * tc - 1.5 * tc**2
        traj = np.stack([x + s * np.cos(h), y + s * np.sin(h), np.full(80, h), vv], -1)
        return Plan(initial=traj, trajectory=traj)


def test_worlds_are_valid_scenes():
    busy_scene().validate()
    road_scene([]).validate()
    p = StopPlanner().plan(busy_scene())
    assert p.trajectory.shape == (80, 4) and p.trajectory[-1, 3] == 0.0

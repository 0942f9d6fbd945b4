"""Small hand-built worlds shared by the tests (a plain module, not a test file).

The tests import it as ``from worlds import ...`` (pytest puts ``tests/`` on ``sys.path``, as for
``_crxml`` and ``_realdata``); test modules do not import helpers from each other.

Building blocks:

* :func:`tracks`: :class:`~diffusearch.types.Tracks` from a states array [N, T, 4]
  (x, y, heading, speed); velocities follow from heading and speed.
* :func:`straight_lane`, :func:`lane_map`, :func:`straight_road`: straight lanes along the x
  axis (borders half a lane width to each side of the centre line) and a :class:`Map` whose
  drivable area is the union of the lane polygons.

Worlds built from them (each keeps the numbers its tests were written against):

* simulator / benchmark / baseline tests: :func:`const_speed`, :func:`road_scene`,
  :func:`busy_scene`, :class:`StopPlanner` (two lanes, 15 m/s, x from -100 to 900 m);
* model / feature tests: :func:`toy_scene`, :func:`transformed` (two lanes, 20 m/s);
* refiner tests (CasADi, PLUTO): :func:`stopped_car_scene`, :func:`cv_prediction`,
  :func:`refiner_setup`, :func:`collides`;
* CLS-metric / PDM-scorer tests: :func:`metrics_road`, :func:`ego_line`, :func:`make_rollout`;
* open-loop baselines: :func:`ego_scene` (an ego alone on a given layout).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Iterable, Sequence

import numpy as np
import shapely

from diffusearch.types import (DT_S, AgentType, Lane, Map, Plan, Prediction, Rollout, Scene,
                               Tracks, VehicleParams)

LANE_W = 3.5  # lane width [m] of every straight road here
SPEED_LIMIT = 15.0  # default speed limit [m/s] of the straight roads


# ============================================================================ building blocks
def tracks(states, ids=None, length=4.7, width=1.9, agent_type=AgentType.CAR, valid=None,
           dt_s: float = DT_S) -> Tracks:
    """Tracks from ``states`` [N, T, 4] (x, y, heading, speed) or a sequence of [T, 4] arrays.

    ``vx, vy`` = speed * (cos, sin)(heading). ``ids`` default ``0 .. N-1`` (int64);
    ``length``, ``width`` and ``agent_type`` are one value for all agents or one per agent;
    ``valid`` [N, T] defaults to all True, and invalid entries are zeroed (as Tracks requires).
    """
    st = np.asarray(np.stack(states) if isinstance(states, (list, tuple)) else states, np.float64)
    n, t = st.shape[:2]
    valid = np.ones((n, t), bool) if valid is None else np.asarray(valid, bool)
    st = np.where(valid[..., None], st, 0.0)
    return Tracks(ids=np.arange(n, dtype=np.int64) if ids is None else np.asarray(ids, np.int64),
                  x=st[..., 0], y=st[..., 1], heading=st[..., 2], speed=st[..., 3],
                  vx=st[..., 3] * np.cos(st[..., 2]), vy=st[..., 3] * np.sin(st[..., 2]),
                  length=np.broadcast_to(np.asarray(length, np.float64), (n,)).copy(),
                  width=np.broadcast_to(np.asarray(width, np.float64), (n,)).copy(),
                  agent_type=np.broadcast_to(np.asarray(agent_type, np.int8), (n,)).copy(),
                  valid=valid, dt_s=dt_s)


def straight_lane(lane_id: int, y: float, x0: float = -100.0, x1: float = 400.0,
                  n_points: int | None = None, width: float = LANE_W,
                  speed_limit_mps: float | None = SPEED_LIMIT, forward: bool = True,
                  **links) -> Lane:
    """A straight lane centred at ``y`` from ``x0`` to ``x1`` (``n_points`` centre-line points,
    default one every 10 m), borders ``width / 2`` to each side. ``forward=False``: driven
    towards -x (the polylines reversed, left border the lower edge). ``links``: the other
    :class:`Lane` fields (successors, adjacent_left, in_intersection, ...)."""
    n = round((x1 - x0) / 10.0) + 1 if n_points is None else n_points
    xs = np.linspace(x0, x1, n)
    c = np.stack([xs, np.full_like(xs, y)], -1)
    off = np.array([0.0, width / 2])
    left, right = c + off, c - off
    if not forward:
        c, left, right = c[::-1], right[::-1], left[::-1]
    return Lane(id=lane_id, centerline=c, left=left, right=right, speed_limit_mps=speed_limit_mps,
                **links)


def lane_map(lanes: Iterable[Lane] | dict[int, Lane], name: str = "") -> Map:
    """A :class:`Map` of ``lanes`` whose drivable area is the union of the lane polygons."""
    lanes = dict(lanes) if isinstance(lanes, dict) else {ln.id: ln for ln in lanes}
    return Map(lanes=lanes, drivable_area=shapely.union_all([ln.polygon() for ln in lanes.values()]),
               name=name)


def straight_road(n_lanes: int = 2, lane_width: float = LANE_W, x0: float = -100.0,
                  x1: float = 400.0, n_points: int | None = None,
                  speed_limit_mps: float | None = SPEED_LIMIT, y0: float = 0.0,
                  lane_ys: Sequence[float] | None = None, linked: bool = True,
                  name: str = "") -> Map:
    """Parallel straight lanes along +x: lane ``k + 1`` centred at ``y0 + k * lane_width`` (or at
    ``lane_ys[k]``), lane 1 the rightmost; ``linked``: neighbours are adjacent_left/right.
    Points as in :func:`straight_lane`."""
    ys = [y0 + k * lane_width for k in range(n_lanes)] if lane_ys is None else list(lane_ys)
    n = len(ys)
    lanes = []
    for k, y in enumerate(ys):
        links = {"adjacent_left": k + 2 if k + 1 < n else None,
                 "adjacent_right": k if k > 0 else None} if linked else {}
        lanes.append(straight_lane(k + 1, y, x0, x1, n_points, lane_width, speed_limit_mps,
                                   **links))
    return lane_map(lanes, name)


# ============================================================================ simulator worlds
def const_speed(x0: float, y: float, v: float, steps: int, current: int = 20, dt: float = 0.1):
    """[T, 4] states moving along +x at constant speed, x = x0 at the current step."""
    t = (np.arange(steps) - current) * dt
    return np.stack([x0 + v * t, np.full(steps, y), np.zeros(steps), np.full(steps, v)], -1)


def road_scene(agents: list[np.ndarray], ego_v: float = 10.0, steps: int = 20 + 1 + 230,
               name: str = "road", valid: np.ndarray | None = None) -> Scene:
    """Two lanes (1 at y = 0, 2 at y = 3.5; x from -100 to 900 m, 15 m/s); the ego (4.7 x 1.9 m,
    id -1) on lane 1 at x = 0 (current step 20) at ``ego_v``; agents (4.5 x 1.8 m, ids 10, 11,
    ...) from [T, 4] state arrays."""
    ego = tracks(const_speed(0.0, 0.0, ego_v, steps)[None], ids=[-1])
    ag = tracks(np.stack(agents), ids=np.arange(len(agents)) + 10, length=4.5, width=1.8,
                valid=valid) if agents else Tracks.empty(steps)
    road = straight_road(x0=-100.0, x1=900.0, name="straight")
    return Scene(map=road, agents=ag, ego=ego, current=20, route=(1,),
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


# ============================================================================ model worlds
def toy_scene(n_agents: int = 5, seed: int = 0, ego_speed: float = 10.0, T: int = 121,
              current: int = 20, stopped_ahead_m: float | None = None,
              lane_ys: tuple = (0.0, 3.5)) -> Scene:
    """Straight road along +x (x from -100 to 400 m, 30 points, 20 m/s) with lanes centred at
    ``lane_ys`` (default two lanes; one at y = 0); ego at the origin in that lane at
    ``ego_speed``, which is the route; agents (4.5 x 1.8 m) in random lanes at constant speed.

    With ``stopped_ahead_m`` a stopped car sits in the ego lane that far ahead (the ego's
    constant-velocity future collides with it).
    """
    rng = np.random.default_rng(seed)
    m = straight_road(x0=-100.0, x1=400.0, n_points=30, speed_limit_mps=20.0, lane_ys=lane_ys,
                      name="toy")
    t = (np.arange(T) - current) * 0.1

    def cv(ids, x0, y0, v):
        st = np.stack(np.broadcast_arrays(x0[:, None] + v[:, None] * t[None], y0[:, None], 0.0,
                                          v[:, None]), -1)
        return tracks(st, ids=ids, length=4.5, width=1.8)

    ego = cv([0], np.array([0.0]), np.array([0.0]), np.array([ego_speed]))
    ax = rng.uniform(-40, 80, n_agents)
    ay = rng.choice(np.asarray(lane_ys, float), n_agents)
    av = rng.uniform(5, 15, n_agents)
    if stopped_ahead_m is not None:
        ax[0], ay[0], av[0] = stopped_ahead_m, 0.0, 0.0
    ag = cv(list(range(1, n_agents + 1)), ax, ay, av)
    return Scene(map=m, agents=ag, ego=ego, current=current, route=(1 + lane_ys.index(0.0),),
                 name=f"toy{seed}")


def transformed(scene: Scene, angle: float, shift: np.ndarray) -> Scene:
    """The same scene rotated by ``angle`` about the map origin and then shifted by ``shift``."""
    c, s = np.cos(angle), np.sin(angle)
    R = np.array([[c, -s], [s, c]])

    def pts(p):
        return p @ R.T + shift

    def tr(t: Tracks) -> Tracks:
        xy = pts(np.stack([t.x, t.y], -1))
        v = np.stack([t.vx, t.vy], -1) @ R.T
        h = (t.heading + angle + np.pi) % (2 * np.pi) - np.pi
        return dataclasses.replace(t, x=xy[..., 0], y=xy[..., 1], vx=v[..., 0], vy=v[..., 1],
                                   heading=h)

    lanes = {i: dataclasses.replace(ln, centerline=pts(ln.centerline), left=pts(ln.left),
                                    right=pts(ln.right)) for i, ln in scene.map.lanes.items()}
    return dataclasses.replace(scene, map=lane_map(lanes, scene.map.name), agents=tr(scene.agents),
                               ego=tr(scene.ego))


def ego_scene(layout, y0: float, heading: float, speed: float, route=()) -> Scene:
    """The ego alone (4.5 x 1.8 m, id 0) on ``layout.map`` (a synthetic layout), at x = 150 m,
    y = ``y0`` at the current step 20 of 121, moving straight at ``heading`` and ``speed``."""
    T, cur = 121, 20
    t = (np.arange(T) - cur) * 0.1
    c, s = np.cos(heading), np.sin(heading)
    st = np.stack([150.0 + speed * c * t, y0 + speed * s * t, np.full(T, heading),
                   np.full(T, speed)], -1)
    ego = tracks(st[None], ids=[0], length=4.5, width=1.8)
    return Scene(map=layout.map, agents=Tracks.empty(T), ego=ego, current=cur, route=tuple(route),
                 name="lf")


# ============================================================================ refiner world
T_ALL, CURRENT, HORIZON = 101, 20, 80


def stopped_car_scene(gap_m: float | None = 30.0, ego_speed: float = 10.0) -> Scene:
    """Straight two-lane road along +x (lanes at y = 0 and 3.5 m, 3.5 m wide, limit 15 m/s,
    x from -100 to 400 m); the ego at x = 0 in the right lane (current step 20 of 101); a
    stopped car (id 7) ``gap_m`` ahead in its lane (or none). Both 4.7 x 1.9 m."""
    t = (np.arange(T_ALL) - CURRENT) * 0.1
    ego = np.stack([ego_speed * t, 0 * t, 0 * t, np.full_like(t, ego_speed)], -1)[None]
    if gap_m is None:
        agents = Tracks.empty(T_ALL)
    else:
        agents = tracks(np.stack([np.full_like(t, gap_m), 0 * t, 0 * t, 0 * t], -1)[None], ids=[7])
    scene = Scene(map=straight_road(name="f_road"), agents=agents, ego=tracks(ego, ids=[0]),
                  current=CURRENT, route=(1,), name=f"f_road_{gap_m}")
    scene.validate()
    return scene


def cv_prediction(scene: Scene, steps: int = HORIZON) -> Prediction:
    """Constant-velocity ego proposal; agents = their recorded futures."""
    s0 = scene.ego_state
    t = np.arange(1, steps + 1) * 0.1
    ego = np.stack([s0[0] + s0[3] * np.cos(s0[2]) * t, s0[1] + s0[3] * np.sin(s0[2]) * t,
                    np.full_like(t, s0[2]), np.full_like(t, s0[3])], -1)
    fut = scene.agents_future(steps)
    return Prediction(ego=ego, agents=fut.states(), agent_ids=fut.ids,
                      agent_size=np.stack([fut.length, fut.width], -1),
                      agent_type=fut.agent_type, agent_valid=fut.valid, source="test_cv")


@functools.cache
def refiner_setup(gap_m=30.0, ego_speed=10.0):
    """(:func:`stopped_car_scene`, its constant-velocity prediction, planning context with a
    0.5 m ESDF, default objectives); cached."""
    from diffusearch.objectives import ObjectiveSet, planning_context

    scene = stopped_car_scene(gap_m, ego_speed)
    pred = cv_prediction(scene)
    ctx = planning_context(scene, pred, esdf_resolution_m=0.5)
    return scene, pred, ctx, ObjectiveSet.default()


def collides(traj, ctx) -> bool:
    """Whether the ego box along ``traj`` [T, 4] hits an agent of the planning context (FCL)."""
    from diffusearch.geometry import fcl_first_collision

    v = ctx.vehicle
    ego = np.concatenate([traj[:, :3], np.broadcast_to([v.length_m, v.width_m],
                                                       (traj.shape[0], 2))], 1)
    return fcl_first_collision(ego, ctx.agent_boxes, ctx.agent_valid) >= 0


# ============================================================================ CLS-metric world
def metrics_road() -> Map:
    """The CLS-metric test world: a straight road along +x, two same-direction lanes (1 | 2,
    then 11 | 12 after x = 150) and one opposite lane (13 then 3) on the left; 3.5 m lanes
    (31 points each), speed limit 15 m/s; lane 1's right edge at y = 0."""
    def lane(lid, x0, x1, y_right, forward=True, **kw):
        return straight_lane(lid, y_right + LANE_W / 2, x0, x1, 31, forward=forward, **kw)

    return lane_map([
        lane(1, 0, 150, 0.0, successors=(11,), adjacent_left=2),
        lane(2, 0, 150, LANE_W, successors=(12,), adjacent_right=1),
        lane(11, 150, 300, 0.0, predecessors=(1,), adjacent_left=12),
        lane(12, 150, 300, LANE_W, predecessors=(2,), adjacent_right=11),
        lane(13, 150, 300, 2 * LANE_W, forward=False, successors=(3,)),
        lane(3, 0, 150, 2 * LANE_W, forward=False, predecessors=(13,)),
    ], name="straight")


def ego_line(x0, y0, speed, steps, heading=0.0, accel=0.0, dt=0.1):
    """[steps, 4] straight-line centre states with constant acceleration (speed clamped >= 0)."""
    t = np.arange(steps) * dt
    v = np.maximum(speed + accel * t, 0.0)
    s = np.concatenate([[0.0], np.cumsum(v[:-1] * dt)])
    return np.stack([x0 + s * np.cos(heading), y0 + s * np.sin(heading),
                     np.full(steps, heading), v], -1)


def sized_tracks(states: list[np.ndarray], types=None, sizes=None, ids=None) -> Tracks:
    """:func:`tracks` of a list of [T, 4] arrays with ``sizes`` as (length, width) pairs
    (default 4.7 x 1.9 m) and ids from 100."""
    if not states:
        return Tracks.empty(0)
    sz = np.array(sizes if sizes is not None else [(4.7, 1.9)] * len(states), float)
    return tracks(states, ids=np.arange(100, 100 + len(states)) if ids is None else ids,
                  length=sz[:, 0], width=sz[:, 1],
                  agent_type=AgentType.CAR if types is None else np.asarray(types, np.int8))


def make_rollout(ego, agents=(), expert=None, map_=None, accel=None, types=None, sizes=None,
                 ids=None) -> Rollout:
    """A rollout on ``map_`` (default :func:`metrics_road`) with ego states [T, 4], agents as a
    list of [T, 4] arrays (see :func:`sized_tracks`), the expert (default the ego), route (1, 11)."""
    ego = np.asarray(ego, float)
    t_n = ego.shape[0]
    ag = sized_tracks(list(agents), types, sizes, ids) if len(agents) else Tracks.empty(t_n)
    exp = ego if expert is None else np.asarray(expert, float)
    return Rollout(scene_name="test", dataset="synthetic", map=map_ or metrics_road(),
                   vehicle=VehicleParams(), ego=ego,
                   ego_accel=np.gradient(ego[:, 3], 0.1) if accel is None else accel,
                   ego_steer=np.zeros(t_n), agents=ag, expert=exp,
                   expert_valid=np.ones(len(exp), bool), route=(1, 11))

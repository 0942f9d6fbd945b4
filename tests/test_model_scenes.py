"""Tiny analytic scenes for the model tests (a straight two-lane road, constant-velocity traffic)."""

import numpy as np
import shapely

from diffusearch.types import Lane, Map, Scene, Tracks


def _tracks(ids, x0, y0, v, t):
    n, T = len(ids), len(t)
    x = x0[:, None] + v[:, None] * np.clip(t, None, None)[None]
    z = np.zeros((n, T))
    return Tracks(ids=np.array(ids, np.int64), x=x, y=np.repeat(y0[:, None], T, 1), heading=z.copy(),
                  speed=np.repeat(v[:, None], T, 1), vx=np.repeat(v[:, None], T, 1), vy=z.copy(),
                  length=np.full(n, 4.5), width=np.full(n, 1.8), agent_type=np.zeros(n, np.int8),
                  valid=np.ones((n, T), bool))


def toy_scene(n_agents: int = 5, seed: int = 0, ego_speed: float = 10.0, T: int = 121,
              current: int = 20, stopped_ahead_m: float | None = None,
              lane_ys: tuple = (0.0, 3.5)) -> Scene:
    """Straight road along +x with lanes centred at ``lane_ys`` (default two lanes; one at
    y = 0); ego at the origin in that lane at ``ego_speed``, which is the route; agents in
    random lanes.

    With ``stopped_ahead_m`` a stopped car sits in the ego lane that far ahead (the ego's
    constant-velocity future collides with it).
    """
    rng = np.random.default_rng(seed)
    lanes = {}
    n = len(lane_ys)
    for i, yc in enumerate(lane_ys):
        xs = np.linspace(-100, 400, 30)
        lanes[i + 1] = Lane(id=i + 1, centerline=np.stack([xs, np.full_like(xs, yc)], -1),
                            left=np.stack([xs, np.full_like(xs, yc + 1.75)], -1),
                            right=np.stack([xs, np.full_like(xs, yc - 1.75)], -1),
                            adjacent_left=i + 2 if i + 1 < n else None,
                            adjacent_right=i if i > 0 else None, speed_limit_mps=20.0)
    area = shapely.union_all([ln.polygon() for ln in lanes.values()])
    m = Map(lanes=lanes, drivable_area=area, name="toy")
    t = (np.arange(T) - current) * 0.1
    ego = _tracks([0], np.array([0.0]), np.array([0.0]), np.array([ego_speed]), t)
    ax = rng.uniform(-40, 80, n_agents)
    ay = rng.choice(np.asarray(lane_ys, float), n_agents)
    av = rng.uniform(5, 15, n_agents)
    if stopped_ahead_m is not None:
        ax[0], ay[0], av[0] = stopped_ahead_m, 0.0, 0.0
    ag = _tracks(list(range(1, n_agents + 1)), ax, ay, av, t)
    return Scene(map=m, agents=ag, ego=ego, current=current, route=(1 + lane_ys.index(0.0),),
                 name=f"toy{seed}")


def transformed(scene: Scene, angle: float, shift: np.ndarray) -> Scene:
    """The same scene rotated by ``angle`` about the map origin and then shifted by ``shift``."""
    import dataclasses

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
    area = shapely.union_all([ln.polygon() for ln in lanes.values()])
    m = Map(lanes=lanes, drivable_area=area, name=scene.map.name)
    return dataclasses.replace(scene, map=m, agents=tr(scene.agents), ego=tr(scene.ego))


def test_toy_scene_is_valid():
    sc = toy_scene(stopped_ahead_m=30.0)
    sc.validate()
    assert sc.agents.speed[0, sc.current] == 0.0

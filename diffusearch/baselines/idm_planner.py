"""IDM lane-following planner (like nuPlan's ``IDMPlanner``) and the reference-path helpers
shared with PDM-Closed.

The reference path is the centreline of the scene's route lanes (else the lane under the ego
followed along its straightest successors), resampled every 0.5 m, smoothed where the route
changes lanes, and extended straight. Along it, the IDM law (``diffusearch.idm.idm_accel``)
produces the longitudinal profile: leaders are the agents whose current box is on the path
(within half the ego's width plus half theirs), moving along it at their current speed
projected on the path; the end of the mapped route lanes is a stop (drone maps are small:
driving past their end leaves the drivable area).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from diffusearch import map_index
from diffusearch.idm import idm_accel
from diffusearch.types import DT_S, HORIZON_STEPS, Plan, Scene

PATH_STEP_M = 0.5


@dataclass(frozen=True, slots=True)
class RefPath:
    """A resampled reference polyline.

    Attributes:
        xy: [P, 2] points every ``PATH_STEP_M`` [m], map frame.
        heading: [P] tangent heading [rad].
        speed_limit: [P] speed limit [m/s] of the lane at each point (NaN: unknown).
        end_s: arc length [m] where the mapped lanes end (the straight extension follows).
    """

    xy: np.ndarray
    heading: np.ndarray
    speed_limit: np.ndarray
    end_s: float = np.inf

    @property
    def length_m(self) -> float:
        return (self.xy.shape[0] - 1) * PATH_STEP_M

    def project(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Arc length [m] and signed lateral offset [m] (left > 0) of points ``[..., 2]``."""
        p = np.asarray(xy, float)
        d = p[..., None, :] - self.xy  # [..., P, 2]
        j = np.argmin((d**2).sum(-1), axis=-1)
        h = self.heading[j]
        dd = np.take_along_axis(d, j[..., None, None].repeat(2, -1), axis=-2)[..., 0, :]
        lon = dd[..., 0] * np.cos(h) + dd[..., 1] * np.sin(h)
        lat = -dd[..., 0] * np.sin(h) + dd[..., 1] * np.cos(h)
        return j * PATH_STEP_M + lon, lat

    def pose(self, s: np.ndarray, offset_m: np.ndarray | float = 0.0):
        """(x, y, heading) at arc lengths ``s`` [...] shifted left by ``offset_m`` (broadcast)."""
        g = np.clip(np.asarray(s, float) / PATH_STEP_M, 0.0, self.xy.shape[0] - 1.000001)
        j = np.floor(g).astype(np.int64)
        f = g - j
        xy = (1 - f)[..., None] * self.xy[j] + f[..., None] * self.xy[j + 1]
        h = self.heading[j]
        off = np.asarray(offset_m, float)
        return xy[..., 0] - off * np.sin(h), xy[..., 1] + off * np.cos(h), h


def _lane_chain(scene: Scene, max_len_m: float = 400.0) -> list[int]:
    """Route lanes from the ego's lane on; else the lane under the ego + straightest successors."""
    lanes = scene.map.lanes
    x, y, h = scene.ego_state[:3]
    here = map_index.lanes_at(scene.map, np.array([x, y]))
    route = [lid for lid in scene.route if lid in lanes]
    if route:
        start = next((k for k, lid in enumerate(route) if lid in here), None)
        if start is not None:
            return route[start:]
        if not here:
            return route
    if not here:
        return []

    def heading_err(lid):
        c = lanes[lid].centerline
        j = int(np.argmin(((c - [x, y]) ** 2).sum(1)))
        j = min(j, len(c) - 2)
        d = c[j + 1] - c[j]
        return abs((np.arctan2(d[1], d[0]) - h + np.pi) % (2 * np.pi) - np.pi)

    chain = [min(here, key=heading_err)]
    total = lanes[chain[0]].length_m
    while total < max_len_m and lanes[chain[-1]].successors and len(chain) < 50:
        cur = lanes[chain[-1]].centerline
        h_end = np.arctan2(*(cur[-1] - cur[-2])[::-1])

        def turn(lid):
            c = lanes[lid].centerline
            hh = np.arctan2(*(c[min(3, len(c) - 1)] - c[0])[::-1])
            return abs((hh - h_end + np.pi) % (2 * np.pi) - np.pi)

        nxt = min((s for s in lanes[chain[-1]].successors if s not in chain), key=turn, default=None)
        if nxt is None:
            break
        chain.append(nxt)
        total += lanes[nxt].length_m
    return chain


def reference_path(scene: Scene, extend_m: float = 150.0, smooth_m: float = 30.0,
                   cache: dict | None = None) -> RefPath:
    """Reference path of the ego (see module docstring); a straight line if no lane is found.

    ``cache`` (a dict owned by the caller) reuses the path of the same lane chain on the same map.
    """
    chain = _lane_chain(scene)
    key = (id(scene.map), tuple(chain), extend_m, smooth_m)
    if cache is not None and chain and key in cache and cache[key][0] is scene.map:
        return cache[key][1]
    path = _build_path(scene, chain, extend_m, smooth_m)
    if cache is not None and chain:
        if len(cache) > 64:
            cache.clear()
        cache[key] = (scene.map, path)
    return path


def _lane_change(xy, sl, c, c_sl, ego, lead_s: float = 2.0, lead_m: float = 10.0):
    """Join a route lane ``c`` [P, 2] that is not a successor (a lane change) to the path so far.

    The path so far is cut at the later of (the ego's projection + ``lead_m + lead_s * v``) and
    its point nearest to ``c``'s start; of ``c`` only the points ahead of the cut are kept (the
    smoothing in :func:`reference_path` turns the step into a lane change).
    """
    seg = np.hypot(*np.diff(xy, axis=0).T)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    j_ego = int(np.argmin(((xy - ego[:2]) ** 2).sum(1)))
    j_lead = int(np.searchsorted(s, s[j_ego] + lead_m + lead_s * max(float(ego[3]), 0.0)))
    j_start = int(np.argmin(((xy - c[0]) ** 2).sum(1)))
    j = min(max(j_lead, j_start), len(xy) - 1)
    xy, sl = xy[: j + 1], sl[: j + 1]
    d = np.diff(c, axis=0, append=c[-1:] + (c[-1:] - c[-2:-1]))
    ahead = ((c - xy[-1]) * d).sum(1) > 1e-6
    return xy, sl, c[ahead], c_sl[ahead]


def _build_path(scene: Scene, chain: list[int], extend_m: float, smooth_m: float) -> RefPath:
    lanes = scene.map.lanes
    x, y, h = scene.ego_state[:3]
    xy, sl = np.zeros((0, 2)), np.zeros(0)
    for k, lid in enumerate(chain):
        c = lanes[lid].centerline
        lim = lanes[lid].speed_limit_mps
        c_sl = np.full(len(c), np.nan if not lim else float(lim))
        if k and lid not in lanes[chain[k - 1]].successors and len(xy) >= 2:
            xy, sl, c, c_sl = _lane_change(xy, sl, c, c_sl, scene.ego_state)
        xy, sl = np.concatenate([xy, c]), np.concatenate([sl, c_sl])
    pts = len(xy) > 0
    if pts:
        keep = np.concatenate([[True], np.hypot(*np.diff(xy, axis=0).T) > 1e-3])
        xy, sl = xy[keep], sl[keep]
        if len(xy) < 2:
            xy = np.stack([xy[0], xy[0] + [np.cos(h), np.sin(h)]])
            sl = np.repeat(sl[:1], 2)
    else:
        xy = np.array([[x, y], [x + np.cos(h), y + np.sin(h)]]) - 20.0 * np.array([np.cos(h), np.sin(h)])
        sl = np.full(2, np.nan)
    # straight extension at both ends
    d0, d1 = xy[1] - xy[0], xy[-1] - xy[-2]
    d0, d1 = d0 / np.linalg.norm(d0), d1 / np.linalg.norm(d1)
    xy = np.concatenate([xy[:1] - 30.0 * d0, xy, xy[-1:] + extend_m * d1])
    sl = np.concatenate([sl[:1], sl, sl[-1:]])
    seg = np.hypot(*np.diff(xy, axis=0).T)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    grid = np.arange(0.0, s[-1], PATH_STEP_M)
    gx, gy = np.interp(grid, s, xy[:, 0]), np.interp(grid, s, xy[:, 1])
    gl = sl[np.clip(np.searchsorted(s, grid, side="right") - 1, 0, len(sl) - 1)]
    k = max(int(smooth_m / PATH_STEP_M) | 1, 1)
    if k > 1 and len(grid) > k:  # moving average: smooth the jumps where the route changes lanes
        ker = np.ones(k) / k
        pad = k // 2
        gx = np.convolve(np.pad(gx, pad, mode="reflect", reflect_type="odd"), ker, "valid")
        gy = np.convolve(np.pad(gy, pad, mode="reflect", reflect_type="odd"), ker, "valid")
    gxy = np.stack([gx, gy], -1)
    d = np.diff(gxy, axis=0)
    head = np.arctan2(d[:, 1], d[:, 0])
    end_s = float(s[-2]) if pts else np.inf  # the last mapped point (before the extension)
    return RefPath(xy=gxy, heading=np.concatenate([head, head[-1:]]), speed_limit=gl, end_s=end_s)


def target_speed(scene: Scene, path: RefPath, s_ego: float, default_mps: float = 10.0) -> float:
    """Desired speed [m/s]: the lane's speed limit; where unknown, the traffic speed.

    Without a limit: max(default, median speed of same-direction agents within 60 m, ego speed).
    """
    j = int(np.clip(s_ego / PATH_STEP_M, 0, len(path.speed_limit) - 1))
    lim = path.speed_limit[j]
    if np.isfinite(lim) and lim > 0:
        return float(lim)
    a, c = scene.agents, scene.current
    ego = scene.ego_state
    ok = a.valid[:, c] & (np.hypot(a.x[:, c] - ego[0], a.y[:, c] - ego[1]) < 60.0)
    ok &= np.cos(a.heading[:, c] - ego[2]) > 0.7
    traffic = float(np.median(a.speed[ok, c])) if ok.any() else 0.0
    return max(default_mps, traffic, float(ego[3]))


def idm_rollout(scene: Scene, path: RefPath, v_target: np.ndarray, offset_m: np.ndarray,
                steps: int = HORIZON_STEPS, dt_s: float = DT_S, s0_m: float = 1.0,
                headway_s: float = 1.5, accel_mps2: float = 1.0, decel_mps2: float = 2.0,
                stop_at_end: bool = True) -> np.ndarray:
    """IDM plans along the (laterally offset) path for K target speeds, batched.

    Args:
        v_target: [K] desired speeds [m/s].
        offset_m: [K] lateral offsets of the path [m] (left > 0).
    Returns:
        [K, steps, 4] centre states at steps 1..steps.
    """
    v_target = np.asarray(v_target, float)
    offset_m = np.broadcast_to(np.asarray(offset_m, float), v_target.shape)
    veh, ego = scene.vehicle, scene.ego_state
    s_e, _ = path.project(ego[:2])
    a, c = scene.agents, scene.current
    ok = a.valid[:, c]
    ax, ay, ah, av = a.x[ok, c], a.y[ok, c], a.heading[ok, c], a.speed[ok, c]
    al = a.length[ok]
    aw = a.width[ok]
    s_a, lat_a = path.project(np.stack([ax, ay], -1)) if ok.any() else (np.zeros(0), np.zeros(0))
    j = np.clip((s_a / PATH_STEP_M).astype(int), 0, len(path.heading) - 1)
    v_along = av * np.cos(ah - path.heading[j]) if ok.any() else np.zeros(0)
    on_path = np.abs(lat_a[None] - offset_m[:, None]) < 0.5 * (veh.width_m + aw)[None] + 0.3  # [K, M]
    ahead = s_a > s_e  # [M]
    cand = on_path & ahead[None]
    k = v_target.shape[0]
    s = np.full(k, s_e)
    v = np.full(k, max(float(ego[3]), 0.0))
    out = np.zeros((k, steps, 4))
    s_all = np.zeros((k, steps))
    end = min(path.length_m - 1.0, path.end_s)  # the route ends where the map does: stop
    for t in range(steps):  # sequential: the planning horizon
        s_lead = s_a + v_along * dt_s * t  # [M] constant speed along the path
        gap = np.where(cand, s_lead[None] - s[:, None] - 0.5 * (veh.length_m + al)[None], np.inf)
        jl = np.argmin(gap, axis=1) if gap.shape[1] else np.zeros(k, int)
        g = gap[np.arange(k), jl] if gap.shape[1] else np.full(k, np.inf)
        vl = np.where(np.isfinite(g), np.maximum(v_along[jl], 0.0) if gap.shape[1] else 0.0, 0.0)
        if stop_at_end:
            g_end = end - s - 0.5 * veh.length_m
            use_end = g_end < g
            g, vl = np.where(use_end, g_end, g), np.where(use_end, 0.0, vl)
        g = np.where(np.isfinite(g), g, 1e6)
        acc = idm_accel(v, np.maximum(v_target, 0.1), np.maximum(g, s0_m), vl, s0=s0_m,
                        T=headway_s, a=accel_mps2, b=decel_mps2)
        acc = np.clip(acc, -decel_mps2, accel_mps2)
        s = s + v * dt_s
        v = np.maximum(0.0, v + acc * dt_s)
        s_all[:, t], out[:, t, 3] = s, v
    out[..., 0], out[..., 1], out[..., 2] = path.pose(s_all, offset_m[:, None])
    return out


class IDMPlanner:
    """IDM lane following along the reference path (nuPlan's IDMPlanner analogue)."""

    def __init__(self, horizon: int = HORIZON_STEPS, decel_mps2: float = 3.0):
        self.horizon = int(horizon)
        self.decel_mps2 = float(decel_mps2)
        self._paths: dict = {}

    def plan(self, scene: Scene) -> Plan:
        """IDM along the reference path (``initial`` = ``trajectory``); ``extras``:
        ``target_speed_mps``."""
        path = reference_path(scene, cache=self._paths)
        s_e, _ = path.project(scene.ego_state[:2])
        v0 = target_speed(scene, path, float(s_e))
        traj = idm_rollout(scene, path, np.array([v0]), np.zeros(1), steps=self.horizon,
                           dt_s=scene.dt_s, decel_mps2=self.decel_mps2)[0]
        return Plan(initial=traj, trajectory=traj, extras={"target_speed_mps": v0})

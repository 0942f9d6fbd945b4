"""Traffic agents of the closed loop: non-reactive log replay and reactive IDM agents.

Both models share one interface, used by :func:`diffusearch.sim.simulator.simulate`:
``init(scene)`` once, then ``states(i)`` -> agent states at simulation step ``i`` and
``step(i, ego_state)`` to advance from step ``i`` to ``i + 1`` (IDM agents see the ego at
step ``i``, as nuPlan's observation update does).

Reactive IDM agents follow nuPlan's ``idm_agents`` observation
(``/work/shared/docs/NUPLAN_METRICS.md`` section 3) with these documented deviations:

* path: each vehicle follows its own *recorded* path (its logged positions from the start
  on, extended straight past the end of its log) instead of a lane-graph route snapped to
  centrelines; drone maps often lack connectors, and this keeps lane changes and turns;
* desired speed ``v0``: the agent's logged speed at the same time (held after its log ends)
  instead of the route's speed limit, so an unobstructed agent reproduces its log speed and
  waits where its log waited (there are no traffic-light states in the data);
* leaders: any box (ego, other agents, open-loop objects) that overlaps the path ahead,
  inflated by half the agent's width, within ``20 m + 3 s * v``; the gap is measured along
  the path from the front bumper (sampled every ``path_step_m``);
* all agents are updated simultaneously from the previous step (nuPlan: sequentially);
* bicycles and motorcycles are replayed from the log (nuPlan drops bicycles).
As in nuPlan: only vehicles (car, truck, bus) observed at the start become IDM agents; a
vehicle whose box overlaps the ego at the start, or that appears later, is dropped; an agent
farther than 100 m from the ego is removed for good; IDM s0 = 1 m, T = 1.5 s, a = 1, b = 2.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from diffusearch.geometry import box_signed_distance
from diffusearch.idm import idm_accel
from diffusearch.types import VEHICLE_TYPES, Scene

AGENT_MODES = ("log", "idm")


@dataclass(frozen=True, slots=True)
class IDMParams:
    """IDM parameters of the reactive agents (nuPlan's ``idm_agents_observation.yaml``)."""

    s0_m: float = 1.0
    headway_s: float = 1.5
    accel_mps2: float = 1.0
    decel_mps2: float = 2.0
    lookahead_m: float = 20.0  # + lookahead_time_s * v
    lookahead_time_s: float = 3.0
    path_step_m: float = 0.5  # path resampling
    probe_step_m: float = 1.0  # leader search sampling along the path
    extend_m: float = 300.0  # straight extension past the end of the log
    max_distance_m: float = 100.0  # agents farther than this from the ego are removed


@dataclass(frozen=True, slots=True)
class AgentStates:
    """Agent states at one simulation step (all arrays [N])."""

    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    speed: np.ndarray
    valid: np.ndarray


class LogAgents:
    """Non-reactive agents: every recorded track replayed as logged (CLS-NR)."""

    mode = "log"

    def __init__(self, scene: Scene, steps: int, seed: int = 0):
        a, c = scene.agents, scene.current
        self._cols = slice(c, c + steps)
        w = a.window(c, c + steps)
        self._w = w

    def states(self, i: int) -> AgentStates:
        w = self._w
        return AgentStates(w.x[:, i], w.y[:, i], w.heading[:, i], w.speed[:, i], w.valid[:, i])

    def step(self, i: int, ego_state: np.ndarray, ego_box_lw: tuple[float, float]) -> None:
        """Log replay ignores the ego."""

    @property
    def info(self) -> dict:
        return {"agents": "log"}


def _resample_path(xy: np.ndarray, heading0: float, step_m: float, extend_m: float,
                   min_seg_m: float = 0.25) -> np.ndarray:
    """Recorded positions [K, 2] -> path points [P, 2] every ``step_m`` metres (extended straight)."""
    pts: Any = [xy[0]]  # a list, then its array
    for p in xy[1:]:  # drop standstill jitter (setup only, once per agent)
        if np.hypot(*(p - pts[-1])) >= min_seg_m:
            pts.append(p)
    pts = np.asarray(pts)
    if len(pts) >= 2:
        d_end = pts[-1] - pts[-2]
        h_end = float(np.arctan2(d_end[1], d_end[0]))
    else:
        h_end = heading0
    pts = np.concatenate([pts, pts[-1:] + extend_m * np.array([[np.cos(h_end), np.sin(h_end)]])])
    seg = np.hypot(*np.diff(pts, axis=0).T)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    grid = np.arange(0.0, s[-1], step_m)
    return np.stack([np.interp(grid, s, pts[:, 0]), np.interp(grid, s, pts[:, 1])], -1)


class IDMAgents:
    """Reactive IDM agents along their recorded paths (CLS-R); see the module docstring."""

    mode = "idm"

    def __init__(self, scene: Scene, steps: int, seed: int = 0, params: IDMParams = IDMParams()):
        self._idm_accel = idm_accel
        self.p = params
        a, c = scene.agents, scene.current
        self._log = a.window(c, c + steps)  # [N, steps]
        n = a.num_agents
        self._length, self._width = a.length.astype(float), a.width.astype(float)
        is_vehicle = np.isin(a.agent_type, [int(t) for t in VEHICLE_TYPES])
        start_valid = a.valid[:, c]
        ego_box = np.array([*scene.ego_state[:3], scene.vehicle.length_m, scene.vehicle.width_m])

        overlap = np.zeros(n, bool)
        if n:
            overlap = box_signed_distance(a.boxes()[:, c], ego_box[None]) < 0.0
        self.idm = is_vehicle & start_valid & ~overlap  # [N] simulated by IDM
        self.open_loop = ~is_vehicle  # [N] replayed from the log
        self.dropped_at_start = int((is_vehicle & start_valid & overlap).sum())
        # desired speed: logged speed, held after the log ends (before: first valid)
        v0 = np.where(self._log.valid, self._log.speed, np.nan)
        self._v0 = _fill_hold(v0)  # [N, steps]
        # paths of the IDM agents: recorded positions from the start on, resampled
        idx = np.flatnonzero(self.idm)
        paths = []
        for k in idx:  # setup only: one polyline per agent
            cols = np.flatnonzero(a.valid[k, c:]) + c
            xy = np.stack([a.x[k, cols], a.y[k, cols]], -1)
            paths.append(_resample_path(xy, float(a.heading[k, c]), params.path_step_m,
                                        params.extend_m))
        p_max = max((len(q) for q in paths), default=2)
        self._path = np.zeros((n, p_max, 2))
        self._path_len = np.zeros(n)
        for j, (k, q) in enumerate(zip(idx, paths)):
            self._path[k, : len(q)] = q
            self._path[k, len(q):] = q[-1]
            self._path_len[k] = (len(q) - 1) * params.path_step_m
        d = np.diff(self._path, axis=1)
        self._path_heading = np.arctan2(d[..., 1], d[..., 0])  # [N, P-1]
        self._path_heading = np.concatenate([self._path_heading, self._path_heading[:, -1:]], 1)
        self._s = np.zeros(n)
        self._v = np.where(self.idm, a.speed[:, c], 0.0)
        self._alive = self.idm.copy()
        self._i = 0

    # ------------------------------------------------------------------ queries
    def _pose_at(self, s: np.ndarray, rows: np.ndarray | None = None):
        """Path position and heading at arc length ``s`` [K] of agents ``rows`` [K] (default: all)."""
        rows = np.arange(len(s)) if rows is None else rows
        g = np.clip(s / self.p.path_step_m, 0.0, self._path.shape[1] - 1.000001)
        j = np.floor(g).astype(np.int64)
        f = (g - j)[:, None]
        xy = (1 - f) * self._path[rows, j] + f * self._path[rows, j + 1]
        return xy[:, 0], xy[:, 1], self._path_heading[rows, j]

    def states(self, i: int) -> AgentStates:
        if i != self._i:
            raise ValueError(f"IDMAgents.states({i}): the agents are at step {self._i}")
        lg = self._log
        x, y = lg.x[:, i].copy(), lg.y[:, i].copy()
        h, v = lg.heading[:, i].copy(), lg.speed[:, i].copy()
        valid = np.where(self.open_loop, lg.valid[:, i], self._alive)
        if self.idm.any():
            px, py, ph = self._pose_at(self._s)
            x, y = np.where(self.idm, px, x), np.where(self.idm, py, y)
            h, v = np.where(self.idm, ph, h), np.where(self.idm, self._v, v)
        return AgentStates(x, y, h, v, valid & (self.idm | self.open_loop))

    # ------------------------------------------------------------------ dynamics
    def step(self, i: int, ego_state: np.ndarray, ego_box_lw: tuple[float, float]) -> None:
        """Advance the IDM agents from step ``i`` to ``i + 1`` seeing the ego at step ``i``."""
        p = self.p
        cur = self.states(i)
        rows = np.flatnonzero(self._alive)
        if rows.size:
            gap, v_lead = self._leaders(rows, cur, ego_state, ego_box_lw)
            v = self._v[rows]
            v0 = np.maximum(self._v0[rows, min(i, self._v0.shape[1] - 1)], 0.01)
            acc = self._idm_accel(v, v0, np.maximum(gap, p.s0_m), v_lead, s0=p.s0_m,
                                  T=p.headway_s, a=p.accel_mps2, b=p.decel_mps2)
            acc = np.clip(acc, -p.decel_mps2, p.accel_mps2)
            dt = self._log.dt_s
            self._s[rows] += v * dt  # forward Euler as nuPlan: progress with the old speed
            self._v[rows] = np.maximum(0.0, v + acc * dt)
            # removal of far agents (permanent)
            x, y, _ = self._pose_at(self._s[rows], rows)
            far = np.hypot(x - ego_state[0], y - ego_state[1]) > p.max_distance_m
            self._alive[rows[far]] = False
        self._i = i + 1

    def _leaders(self, rows: np.ndarray, cur: AgentStates, ego_state: np.ndarray,
                 ego_lw: tuple[float, float]):
        """Gap [m] along the path to the nearest box on it, and its speed along the path.

        Vectorised over agents x obstacles x probe points.
        """
        p = self.p
        v = self._v[rows]
        half_l = 0.5 * self._length[rows]
        look = p.lookahead_m + p.lookahead_time_s * v  # [R]
        k = int(np.ceil((p.lookahead_m + p.lookahead_time_s * max(float(v.max()), 0.0)
                         + float(half_l.max())) / p.probe_step_m)) + 1
        # probes from the agent's centre on (an overlapping box gives a gap <= 0: stop)
        offs = np.arange(k) * p.probe_step_m - half_l[:, None]  # [R, K] from the front bumper
        s_probe = (self._s[rows] + half_l)[:, None] + offs  # [R, K]
        px, py, ph = self._pose_at(s_probe.ravel(), np.repeat(rows, k))
        px, py, ph = px.reshape(-1, k), py.reshape(-1, k), ph.reshape(-1, k)
        # obstacles: ego + every valid agent (IDM or open-loop)
        ox = np.concatenate([[ego_state[0]], cur.x])
        oy = np.concatenate([[ego_state[1]], cur.y])
        oh = np.concatenate([[ego_state[2]], cur.heading])
        ov = np.concatenate([[ego_state[3]], cur.speed])
        ol = np.concatenate([[ego_lw[0]], self._length])
        ow = np.concatenate([[ego_lw[1]], self._width])
        ovalid = np.concatenate([[True], cur.valid])
        c, s = np.cos(oh), np.sin(oh)
        dx = px[:, None, :] - ox[None, :, None]  # [R, J, K]
        dy = py[:, None, :] - oy[None, :, None]
        lon = dx * c[None, :, None] + dy * s[None, :, None]
        lat = -dx * s[None, :, None] + dy * c[None, :, None]
        infl = 0.5 * self._width[rows][:, None, None]
        hit = ((np.abs(lon) <= 0.5 * ol[None, :, None] + 0.5 * p.probe_step_m)
               & (np.abs(lat) <= 0.5 * ow[None, :, None] + infl))
        hit &= ovalid[None, :, None] & (offs[:, None, :] <= look[:, None, None])
        hit[np.arange(rows.size), rows + 1, :] = False  # not itself
        first = np.where(hit.any(-1), hit.argmax(-1), k)  # [R, J] first probe index on the path
        j_lead = first.argmin(-1)  # [R]
        k_lead = first[np.arange(rows.size), j_lead]
        has = k_lead < k
        gap = np.where(has, offs[np.arange(rows.size), np.minimum(k_lead, k - 1)],
                       self._path_len[rows] - self._s[rows] - half_l)
        dpsi = oh[j_lead] - ph[np.arange(rows.size), np.minimum(k_lead, k - 1)]
        v_lead = np.where(has, np.maximum(ov[j_lead] * np.cos(dpsi), 0.0), 0.0)
        return gap, v_lead

    @property
    def info(self) -> dict:
        return {"agents": "idm", "idm_agents": int(self.idm.sum()),
                "idm_dropped_overlap": self.dropped_at_start,
                "idm_removed_far": int((self.idm & ~self._alive).sum())}


def _fill_hold(a: np.ndarray) -> np.ndarray:
    """Fill NaNs along axis 1 with the last finite value (the first one before it), else 0."""
    out = a.copy()
    n, t = out.shape
    idx = np.where(np.isfinite(out), np.arange(t)[None], -1)
    np.maximum.accumulate(idx, axis=1, out=idx)
    first = np.where(np.isfinite(out).any(1), np.isfinite(out).argmax(1), 0)
    idx = np.where(idx < 0, first[:, None], idx)
    out = np.take_along_axis(out, idx, axis=1)
    return np.nan_to_num(out, nan=0.0)


def make_agents(mode: str, scene: Scene, steps: int, seed: int = 0):
    """Agent model by name: "log" (non-reactive replay) or "idm" (reactive)."""
    if mode == "log":
        return LogAgents(scene, steps, seed)
    if mode == "idm":
        return IDMAgents(scene, steps, seed)
    raise ValueError(f"agents={mode!r}: unknown agent mode, expected one of {AGENT_MODES}")

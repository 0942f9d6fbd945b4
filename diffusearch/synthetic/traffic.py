"""IDM traffic along reference paths: the engine behind the synthetic scenarios.

Every vehicle moves along one :class:`~diffusearch.synthetic.maps.RefPath` by arc length ``s``
with a lateral offset ``d(s)`` (constant lane offset, an on-ramp profile, plus an optional
scripted lane change that progresses with distance, so a vehicle that stops mid-change keeps
its heading). The longitudinal motion is IDM (:func:`diffusearch.idm.idm_accel`) against the
nearest vehicle ahead on the same path whose lateral band overlaps, and against scripted stop
lines (time windows). Vehicles are simulated jointly, vectorised over vehicles; the only loop is
over time. Poses are derived exactly from (s, d): heading = path heading + atan2(d', 1 - k d).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from diffusearch.idm import idm_accel
from diffusearch.synthetic.maps import RefPath, _smoothstep
from diffusearch.types import DT_S, AgentType, Tracks


@dataclass
class VehicleSpec:
    """One simulated vehicle (a mutable builder record, not part of the data model).

    Attributes:
        path: name of its reference path in the layout.
        s0: arc length at step 0 [m].  v0: speed at step 0 [m/s] (along the path).
        v_des: desired speed [m/s].
        d: lateral offset [m], or a function ``d(s)`` (e.g. an on-ramp profile).
        lane_change: (start step, offset change [m], length [m]) or None.
        stops: list of (stop-line arc length [m], [T] bool active mask).
        forced_accel: [T] acceleration overriding IDM where finite, or None.
        static: never moves.
        idm: IDM parameters (s0, T, a, b) and ``max_decel`` (hard braking bound).
        lat_margin_m: extra lateral margin when deciding who is "ahead in my lane".
    """

    path: str
    s0: float
    v0: float
    v_des: float
    length: float = 4.7
    width: float = 1.9
    agent_type: int = int(AgentType.CAR)
    d: float | Callable = 0.0
    lane_change: tuple[int, float, float] | None = None
    stops: list = field(default_factory=list)
    forced_accel: np.ndarray | None = None
    static: bool = False
    idm: dict = field(default_factory=lambda: dict(s0=2.0, T=1.5, a=1.0, b=2.0, max_decel=6.0))
    lat_margin_m: float = 0.3


@dataclass(frozen=True)
class TrafficResult:
    """Simulated states [V, T] of all vehicles (V in the order of the specs)."""

    s: np.ndarray
    v: np.ndarray
    d: np.ndarray
    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    speed: np.ndarray
    valid: np.ndarray
    length: np.ndarray
    width: np.ndarray
    agent_type: np.ndarray

    def boxes(self) -> np.ndarray:
        """[V, T, 5] boxes."""
        v, t = self.x.shape
        return np.stack([self.x, self.y, self.heading,
                         np.broadcast_to(self.length[:, None], (v, t)),
                         np.broadcast_to(self.width[:, None], (v, t))], -1)

    def tracks(self, rows, ids) -> Tracks:
        """Rows of the result as :class:`~diffusearch.types.Tracks` (invalid entries zeroed)."""
        rows = np.asarray(rows, np.int64)
        val = self.valid[rows]
        z = lambda a: np.where(val, a[rows], 0.0)  # noqa: E731
        return make_tracks(ids, z(self.x), z(self.y), z(self.heading), z(self.speed), val,
                           self.length[rows], self.width[rows], self.agent_type[rows])


def make_tracks(ids, x, y, heading, speed, valid, length, width, agent_type) -> Tracks:
    """Assemble :class:`Tracks` from [N, T] arrays (vx, vy from speed and heading)."""
    valid = np.asarray(valid, bool)
    return Tracks(ids=np.asarray(ids, np.int64), x=x, y=y, heading=heading, speed=speed,
                  vx=np.where(valid, speed * np.cos(heading), 0.0),
                  vy=np.where(valid, speed * np.sin(heading), 0.0),
                  length=np.asarray(length, np.float64), width=np.asarray(width, np.float64),
                  agent_type=np.asarray(agent_type, np.int8), valid=valid, dt_s=DT_S)


class _Offsets:
    """Vectorised lateral offset d(s) [V, ...] of all vehicles (base + lane change)."""

    def __init__(self, specs: list[VehicleSpec]):
        self.const = np.array([0.0 if callable(p.d) else float(p.d) for p in specs])
        self.funcs = [(i, p.d) for i, p in enumerate(specs) if callable(p.d)]
        lc = [p.lane_change or (-1, 0.0, 1.0) for p in specs]
        self.lc_step = np.array([c[0] for c in lc], np.int64)
        self.lc_delta = np.array([c[1] for c in lc])
        self.lc_len = np.array([max(c[2], 1.0) for c in lc])
        self.lc_s0 = np.full(len(specs), np.nan)

    def __call__(self, s: np.ndarray) -> np.ndarray:
        d = np.broadcast_to(self.const.reshape((-1,) + (1,) * (s.ndim - 1)), s.shape).copy()
        for i, fn in self.funcs:
            d[i] = fn(s[i])
        shape = (-1,) + (1,) * (s.ndim - 1)
        s0 = self.lc_s0.reshape(shape)
        u = np.where(np.isfinite(s0), (s - s0) / self.lc_len.reshape(shape), 0.0)
        return d + self.lc_delta.reshape(shape) * _smoothstep(u)


def simulate(paths: dict[str, RefPath], specs: list[VehicleSpec], num_steps: int,
             dt_s: float = DT_S, abort_on_ego_overlap: bool = False) -> TrafficResult | None:
    """Simulate all vehicles jointly for ``num_steps`` steps (column 0 = the initial state).

    With ``abort_on_ego_overlap`` the run stops early and returns None as soon as vehicle 0
    (the ego) overlaps another vehicle in path coordinates (|ds| and |dd| below the half sizes).
    """
    n = len(specs)
    names = sorted({p.path for p in specs})
    pid = np.array([names.index(p.path) for p in specs])
    plen = np.array([paths[p.path].length_m for p in specs])
    L = np.array([p.length for p in specs])
    W = np.array([p.width for p in specs])
    static = np.array([p.static for p in specs])
    prm = {k: np.array([p.idm[k] for p in specs]) for k in ("s0", "T", "a", "b", "max_decel")}
    v_des = np.array([p.v_des for p in specs])
    margin = np.array([p.lat_margin_m for p in specs])
    forced = np.full((n, num_steps), np.nan)
    for i, p in enumerate(specs):
        if p.forced_accel is not None:
            forced[i] = p.forced_accel[:num_steps]
    k_stop = max([len(p.stops) for p in specs] + [1])
    stop_s = np.full((n, k_stop), np.nan)
    stop_on = np.zeros((n, k_stop, num_steps), bool)
    for i, p in enumerate(specs):
        for k, (ss, act) in enumerate(p.stops):
            stop_s[i, k], stop_on[i, k] = ss, np.asarray(act, bool)[:num_steps]
    offs = _Offsets(specs)

    s = np.array([p.s0 for p in specs], np.float64)
    v = np.where(static, 0.0, np.array([p.v0 for p in specs], np.float64))
    S, V, D = (np.zeros((n, num_steps)) for _ in range(3))
    same = pid[:, None] == pid[None, :]
    np.fill_diagonal(same, False)
    for t in range(num_steps):  # sequential axis: time
        start = (offs.lc_step == t) & ~np.isfinite(offs.lc_s0)
        offs.lc_s0[start] = s[start]
        d = offs(s)
        S[:, t], V[:, t], D[:, t] = s, v, d
        on_path = (s >= 0.0) & (s <= plen)
        ds = s[None, :] - s[:, None]  # [i, j] = s_j - s_i
        band = 0.5 * (W[:, None] + W[None, :]) + margin[:, None]
        lead = same & (ds > 0) & on_path[None, :] & (np.abs(d[None, :] - d[:, None]) < band)
        gaps = np.where(lead, ds - 0.5 * (L[:, None] + L[None, :]), np.inf)
        if abort_on_ego_overlap and np.any(
                same[0] & on_path & (np.abs(ds[0]) < 0.5 * (L[0] + L))
                & (np.abs(d - d[0]) < 0.5 * (W[0] + W))):
            return None
        j = np.argmin(gaps, axis=1)
        gap = gaps[np.arange(n), j]
        v_lead = v[j]
        sg = stop_s - s[:, None] - 0.5 * L[:, None]  # [V, K] gap to stop lines
        sg = np.where(stop_on[:, :, t] & (sg > -0.5), sg, np.inf).min(axis=1)
        use_stop = sg < gap
        gap, v_lead = np.where(use_stop, sg, gap), np.where(use_stop, 0.0, v_lead)
        acc = idm_accel(v, v_des, gap, v_lead, prm["s0"], prm["T"], prm["a"], prm["b"],
                        prm["max_decel"])
        acc = np.where(np.isfinite(forced[:, t]), forced[:, t], acc)
        acc = np.where(static, 0.0, acc)
        s = s + v * dt_s
        v = np.maximum(v + acc * dt_s, 0.0)
    return _poses(paths, specs, S, V, offs, plen, L, W)


def _poses(paths, specs, S, V, offs: _Offsets, plen, L, W) -> TrafficResult:
    """Exact poses from (s, d): position p(s) + d n(s), heading h + atan2(d', 1 - k d)."""
    n, t = S.shape
    x, y, h, k = (np.zeros((n, t)) for _ in range(4))
    for name in {p.path for p in specs}:
        rows = np.array([i for i, p in enumerate(specs) if p.path == name])
        xy, hh, kk = paths[name].pose(S[rows], 0.0)
        x[rows], y[rows], h[rows], k[rows] = xy[..., 0], xy[..., 1], hh, kk
    d = offs(S)
    eps = 0.05
    dd = (offs(S + eps) - offs(S - eps)) / (2 * eps)
    x, y = x - np.sin(h) * d, y + np.cos(h) * d
    scale = 1.0 - k * d
    heading = (h + np.arctan2(dd, scale) + np.pi) % (2 * np.pi) - np.pi
    speed = V * np.hypot(scale, dd)
    valid = (S >= 0.0) & (S <= plen[:, None])
    return TrafficResult(s=S, v=V, d=d, x=x, y=y, heading=heading, speed=speed, valid=valid,
                         length=L, width=W, agent_type=np.array([p.agent_type for p in specs]))

"""The scenario kinds: each builder draws a map, traffic and the ego's expert from a seeded rng.

Time axis: ``HISTORY_STEPS`` (20) history steps, the current step (index 20), then 230 future
steps (room for a 15 s closed loop plus an 8 s horizon), at 10 Hz. The ego's recorded future is
the "expert": IDM along its lane, plus a scripted lane change / yield where the kind needs one;
the lane-change time or the release time of a yield is searched so that the expert keeps a
clearance of at least ``_EXPERT_MARGIN_M`` to every agent. A drawn scene is accepted only if it
has its kind's property (see ``KIND_NOTES``); otherwise the next draw of the same seeded stream
is tried, so ``make_scenario(kind, seed)`` is deterministic.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from diffusearch.synthetic import checks
from diffusearch.synthetic.maps import (Layout, curve_road, intersection, on_ramp, ramp_offset,
                                        straight_road)
from diffusearch.synthetic.traffic import TrafficResult, VehicleSpec, make_tracks, simulate
from diffusearch.types import HISTORY_STEPS, AgentType, Tracks, VehicleParams

SCENARIO_KINDS: tuple[str, ...] = (
    "free_road", "stopped_vehicle", "lead_brake", "cut_in", "merge_gap", "unprotected_left",
    "pedestrian_crossing", "dense_lane_change", "curve")
DENSITIES: tuple[str, ...] = ("low", "medium", "high")
KIND_NOTES: dict[str, str] = {
    "free_road": "straight road, light traffic; constant velocity is safe (easy)",
    "stopped_vehicle": "a stopped car blocks the ego lane; CV collides; expert changes lane",
    "lead_brake": "the lead brakes hard to a stop; CV collides; expert brakes (IDM)",
    "cut_in": "a slower car cuts in from the next lane; CV collides; expert brakes",
    "merge_gap": "ego on an on-ramp merges into a gap of the main-lane traffic",
    "unprotected_left": "left turn across an oncoming stream; expert yields for a gap",
    "pedestrian_crossing": "a pedestrian crosses the road; CV collides; expert yields",
    "dense_lane_change": "lane change into dense traffic (density low/medium/high)",
    "curve": "curved multi-lane road; lane following is safe, CV leaves the lane",
}
# CV collides within 8 s, while braking in lane at some constant 2..8 m/s^2 is collision-free
# (no follower in the ego lane: the recorded, non-reactive one would rear-end a braking ego)
CV_COLLIDES = frozenset({"stopped_vehicle", "lead_brake", "cut_in", "pedestrian_crossing"})
CV_SAFE = frozenset({"free_road"})
CURRENT = HISTORY_STEPS
FUTURE_STEPS = 230
NUM_STEPS = HISTORY_STEPS + 1 + FUTURE_STEPS
_EXPERT_MARGIN_M = 0.3
# strongest expert braking [m/s^2] accepted per kind ("sensible" experts brake hard only where
# the kind is about hard braking); draws and manoeuvre timings that need more are rejected
EXPERT_MAX_DECEL: dict[str, float] = {
    "free_road": 2.5, "stopped_vehicle": 4.0, "lead_brake": 7.5, "cut_in": 7.5, "merge_gap": 4.0,
    "unprotected_left": 3.5, "pedestrian_crossing": 7.0, "dense_lane_change": 4.5, "curve": 3.0}
_MAX_DRAWS = 25
_EGO = VehicleParams()
_EGO_IDM = dict(s0=2.0, T=1.5, a=1.5, b=2.5, max_decel=7.0)


@dataclass
class _Draft:
    layout: Layout
    result: TrafficResult  # row 0 = ego
    extra: Tracks | None = None  # scripted non-IDM agents (pedestrians)


def _ego_spec(path, s0, v0, v_des, **kw) -> VehicleSpec:
    return VehicleSpec(path, s0, v0, v_des, length=_EGO.length_m, width=_EGO.width_m,
                       idm=dict(_EGO_IDM), lat_margin_m=0.5, **kw)


def _car(rng, path, s0, v, d=0.0, **kw) -> VehicleSpec:
    truck = rng.random() < 0.12
    if truck:
        length, width = rng.uniform(8, 12), 2.5
    else:
        length, width = rng.uniform(4.2, 5.0), rng.uniform(1.75, 2.0)
    kind = AgentType.TRUCK if truck else AgentType.CAR
    return VehicleSpec(path, float(s0), float(v), float(kw.pop("v_des", v)), length=length,
                       width=width, agent_type=int(kind), d=d, **kw)


def _lane_fill(rng, k, width_m, s_lo, s_hi, spacing, v, keep_out=(), path="road", **kw):
    """Cars in lane ``k`` every ~``spacing`` m over [s_lo, s_hi], skipping ``keep_out`` intervals.

    The spacing is at least the IDM equilibrium at speed ``v`` (7 m + 1.5 s * v), so the
    traffic starts settled instead of braking in a compression wave.
    """
    spacing = max(spacing, 7.0 + 1.5 * v)
    out, s = [], s_lo + rng.uniform(0, spacing)
    while s < s_hi:
        if not any(a <= s <= b for a, b in keep_out):
            out.append(_car(rng, path, s, v * rng.uniform(0.97, 1.03), k * width_m, **kw))
        s += spacing * rng.uniform(0.95, 1.3)
    return out


def _clear(res: TrafficResult, extra: Tracks | None, margin: float) -> bool:
    b, v = res.boxes(), res.valid
    ab, av = b[1:], v[1:]
    if extra is not None and extra.num_agents:
        ab, av = np.concatenate([ab, extra.boxes()]), np.concatenate([av, extra.valid])
    return checks.min_clearance(b[0], v[0], ab, av) >= margin


def _brakes_ok(res: TrafficResult, max_decel: float | None) -> bool:
    return max_decel is None or (np.diff(res.v[0]) / 0.1).min() >= -max_decel


def _search(layout, make_specs, candidates, extra=None, done_lc=False,
            max_decel: float | None = None) -> TrafficResult | None:
    """First candidate whose simulation keeps the ego clear of everyone without braking harder
    than ``max_decel`` [m/s^2] (None if no candidate does)."""
    for c in candidates:
        specs = make_specs(c)
        res = simulate(layout.paths, specs, NUM_STEPS, abort_on_ego_overlap=True)
        if res is None:
            continue
        if done_lc and specs[0].lane_change is not None:
            st, _, ln = specs[0].lane_change
            if st >= NUM_STEPS or res.s[0, -1] < res.s[0, st] + ln:
                continue
        if _brakes_ok(res, max_decel) and _clear(res, extra, _EXPERT_MARGIN_M):
            return res
    return None


def _by_gap(layout, make_specs, cands, d_target: float, keep: int = 10) -> list[int]:
    """Lane-change start candidates, best first: ranked by the smaller of the front and rear
    gaps [m] the ego would find in the target lane (offset ``d_target``) in a probe run
    without the lane change."""
    cands = list(cands)
    specs = make_specs(None)
    res = simulate(layout.paths, specs, NUM_STEPS)
    assert res is not None  # only abort_on_ego_overlap runs return None
    t = np.asarray(cands)
    if t.size == 0:
        return []
    ds = res.s[1:] - res.s[0]  # [V-1, T]
    tgt = (np.abs(res.d[1:] - d_target) < 1.0) & res.valid[1:]
    half = 0.5 * (res.length[1:, None] + res.length[0])
    front = np.where(tgt & (ds > 0), ds - half, np.inf).min(0)
    rear = np.where(tgt & (ds <= 0), -ds - half, np.inf).min(0)
    gap = np.minimum(front, rear)  # [T]
    # the worst gap over the manoeuvre (~3 s after its start), not just at its start
    win = np.lib.stride_tricks.sliding_window_view(np.r_[gap, np.full(30, gap[-1])], 31)
    score = win.min(1)[t]
    order = np.argsort(-score, kind="stable")
    return [cands[i] for i in order[:keep]]


# ----------------------------------------------------------------------------- kinds
def _free_road(rng, density):
    n = int(rng.integers(2, 4))
    lim = rng.uniform(20, 28)
    lay = straight_road(n, speed_limit_mps=lim)
    w, k = lay.lane_width_m, int(rng.integers(n))
    v = 0.9 * lim
    se = 150.0
    specs = [_ego_spec("road", se, v, v, d=k * w)]
    specs.append(_car(rng, "road", se + rng.uniform(70, 110), v + rng.uniform(0.5, 2.0), k * w))
    specs.append(_car(rng, "road", se - rng.uniform(40, 60), v - rng.uniform(0, 1.0), k * w))
    for j in range(n):
        if j != k:
            specs += _lane_fill(rng, j, w, 20, 700, rng.uniform(35, 50),
                                lim * rng.uniform(0.85, 1.0), keep_out=[(se - 12, se + 12)])
    return _Draft(lay, simulate(lay.paths, specs, NUM_STEPS))


def _stopped_vehicle(rng, density):
    n = int(rng.integers(2, 4))
    lim = rng.uniform(14, 18)
    lay = straight_road(n, speed_limit_mps=lim)
    w, k = lay.lane_width_m, int(rng.integers(n - 1))
    v = rng.uniform(11, 14)
    se = 150.0
    s_block = se + 2.0 * v + rng.uniform(45, 75)
    stopped = _car(rng, "road", s_block, 0.0, k * w, static=True)
    others = _lane_fill(rng, k + 1, w, 20, 700, rng.uniform(35, 55), lim * 0.9)
    lc_len = max(3.0 * v, 25.0)

    def make(step):
        lc = None if step is None else (step, w, lc_len)
        return [_ego_spec("road", se, v, v, d=k * w, lane_change=lc), stopped, *others]

    res = _search(lay, make, range(CURRENT + 5, CURRENT + 80, 4), done_lc=True,
                  max_decel=EXPERT_MAX_DECEL["stopped_vehicle"])
    return None if res is None else _Draft(lay, res)


def _lead_brake(rng, density):
    n = int(rng.integers(2, 4))
    lim = rng.uniform(16, 22)
    lay = straight_road(n, speed_limit_mps=lim)
    w, k = lay.lane_width_m, int(rng.integers(n))
    v = rng.uniform(0.8, 0.95) * lim
    se = 150.0
    gap = 2.0 + 1.5 * v * rng.uniform(0.8, 1.1)
    dec = rng.uniform(5.0, 7.0)
    t_brake = CURRENT + int(rng.integers(5, 25))
    forced = np.full(NUM_STEPS, np.nan)
    n_brake = int(np.ceil(v / dec / 0.1)) + 3
    forced[t_brake:t_brake + n_brake] = -dec
    forced[t_brake + n_brake:t_brake + n_brake + int(rng.integers(20, 40))] = 0.0
    lead = _car(rng, "road", se + gap + 4.7, v, k * w, forced_accel=forced)
    lead.length = min(lead.length, 5.0)
    specs = [_ego_spec("road", se, v, v, d=k * w), lead]
    for j in range(n):
        if j != k:
            specs += _lane_fill(rng, j, w, 20, 700, rng.uniform(30, 45),
                                lim * rng.uniform(0.8, 1.0))
    return _Draft(lay, simulate(lay.paths, specs, NUM_STEPS))


def _cut_in(rng, density):
    n = int(rng.integers(2, 4))
    lim = rng.uniform(18, 24)
    lay = straight_road(n, speed_limit_mps=lim)
    w, k = lay.lane_width_m, int(rng.integers(n))
    kc = k + 1 if k + 1 < n else k - 1
    v = rng.uniform(14, 19)
    vc = v - rng.uniform(2.0, 5.0)
    se = 150.0
    delta = rng.uniform(8, 16)  # centre distance ahead at the current step [m]
    sc = se + delta + 2.0 * (v - vc)
    lc = (CURRENT + int(rng.integers(3, 12)), (k - kc) * w, vc * rng.uniform(2.5, 3.5))
    cutter = _car(rng, "road", sc, vc, kc * w, lane_change=lc)
    cutter.length, cutter.width = rng.uniform(4.3, 4.9), 1.85
    ego = _ego_spec("road", se, v, v, d=k * w)
    ego.lat_margin_m = 1.5  # reacts as soon as the cutter starts moving over
    specs = [ego, cutter,
             _car(rng, "road", se + rng.uniform(70, 100), v, k * w)]
    for j in range(n):
        if j not in (k,):
            keep = [(sc - 30, sc + 30)] if j == kc else [(se - 10, se + 10)]
            specs += _lane_fill(rng, j, w, 20, 700, rng.uniform(35, 50),
                                vc if j == kc else lim * 0.9, keep_out=keep)
    return _Draft(lay, simulate(lay.paths, specs, NUM_STEPS))


def _merge_gap(rng, density):
    lim = 25.0
    lay = on_ramp(2, speed_limit_mps=lim)
    w, info = lay.lane_width_m, lay.info
    a0, a1 = info["accel_start_s"], info["accel_end_s"]
    vm = rng.uniform(16, 22)
    se, ve = rng.uniform(30, 60), vm - rng.uniform(1.0, 3.0)
    ramp = lambda s: ramp_offset(s, info["ramp_start_s"], a0, w)  # noqa: E731
    lc_len = max(3.0 * vm, 30.0)
    alone = simulate(lay.paths, [_ego_spec("road", se, ve, vm, d=ramp)], NUM_STEPS).s[0]
    t_x = int(np.searchsorted(alone, 0.5 * (a0 + a1 - lc_len)))  # mid lane-change window
    spacing = (7.0 + 1.5 * vm) * rng.uniform(1.0, 1.2)  # IDM equilibrium or a bit more
    gap = 2.0 * spacing + rng.uniform(5, 15)  # room for the ego at equilibrium on both sides
    g0 = alone[t_x] + 0.5 * lc_len - vm * 0.1 * t_x + rng.uniform(-6, 6)
    main = []
    for side in (-1, 1):
        s = g0 + side * 0.5 * gap
        while -50 < s < 700:
            main.append(_car(rng, "road", s, vm, 0.0))
            s += side * spacing * rng.uniform(1.0, 1.15)
    main += _lane_fill(rng, 1, w, 0, 700, rng.uniform(30, 45), vm + 1.0)
    probe = alone
    cands = [t for t in range(CURRENT, NUM_STEPS, 3)
             if probe[t] >= a0 + 2 and probe[t] + lc_len <= a1 - 5]

    def make(step):
        lc = None if step is None else (step, w, lc_len)
        return [_ego_spec("road", se, ve, vm, d=ramp, lane_change=lc), *main]

    res = _search(lay, make, _by_gap(lay, make, cands, 0.0), done_lc=True,
                  max_decel=EXPERT_MAX_DECEL["merge_gap"])
    return None if res is None else _Draft(lay, res)


def _unprotected_left(rng, density):
    lay = intersection()
    stop_s = lay.info["stop_s"]
    ve = rng.uniform(7, 10)
    s_cur = stop_s - rng.uniform(20, 45)
    se = s_cur - 2.0 * ve
    t_arrive = 2.0 + (stop_s - s_cur) / ve
    von = rng.uniform(8, 11)
    oncoming, s = [], stop_s + 10.0 - von * t_arrive + rng.uniform(-10, 10)
    for _ in range(int(rng.integers(2, 6))):
        oncoming.append(_car(rng, "N->S", s, von))
        s -= rng.uniform(12, 40)
    if rng.random() < 0.5:
        oncoming.append(_car(rng, "E->N", stop_s - rng.uniform(20, 50), rng.uniform(6, 9)))

    def make(release):
        active = np.arange(NUM_STEPS) < release
        return [_ego_spec("S->W", se, ve, 9.0, stops=[(stop_s, active)]), *oncoming]

    # the kind is about yielding: turning without waiting must conflict with the stream
    free = simulate(lay.paths, make(0), NUM_STEPS)
    if _clear(free, None, 1.0):
        return None
    held = simulate(lay.paths, make(NUM_STEPS), NUM_STEPS).v[0]  # waits at the line forever
    stopped = int(np.argmax(held < 0.05)) if (held < 0.05).any() else NUM_STEPS
    # release only once the ego has come to a stop at the line (a visible yield)
    for c in range(max(CURRENT, stopped + 3), NUM_STEPS - 80, 5):  # strict margin across traffic
        res = _search(lay, make, [c], max_decel=EXPERT_MAX_DECEL["unprotected_left"])
        if res is not None and _clear(res, None, 1.0):
            return _Draft(lay, res)
    return None


def _pedestrian_crossing(rng, density):
    lim = 13.9
    lay = straight_road(2, speed_limit_mps=lim)
    w = lay.lane_width_m
    ve = rng.uniform(9, 13)
    se = 150.0
    s_cur = se + 2.0 * ve
    xc = s_cur + rng.uniform(35, 60)
    vp = rng.uniform(1.1, 1.6)
    sign = 1.0 if rng.random() < 0.6 else -1.0
    y_lo, y_hi = -0.5 * w - 2.5, 1.5 * w + 2.5  # sidewalk to sidewalk
    y0, y1 = (y_lo, y_hi) if sign > 0 else (y_hi, y_lo)
    t_hit = (xc - 0.3 - 0.5 * _EGO.length_m - s_cur) / ve  # CV ego front at the crosswalk [s]
    t_start = CURRENT * 0.1 + t_hit - abs(0.0 - y0) / vp + rng.uniform(-0.4, 0.4)
    t = 0.1 * np.arange(NUM_STEPS)
    y = y0 + sign * vp * np.clip(t - t_start, 0.0, None)
    y = np.clip(y, min(y0, y1), max(y0, y1))
    walking = (t >= t_start) & (y != y1)
    ped = make_tracks([0], np.full((1, NUM_STEPS), xc), y[None],
                      np.full((1, NUM_STEPS), sign * np.pi / 2),
                      np.where(walking, vp, 0.0)[None], np.ones((1, NUM_STEPS), bool), [0.6], [0.6],
                      [int(AgentType.PEDESTRIAN)])
    on_road = (y > -0.5 * w - 1.5) & (y < 1.5 * w + 1.5)
    stop = [(xc - 1.5, on_road)]
    specs = [_ego_spec("road", se, ve, ve, stops=stop)]
    specs += _lane_fill(rng, 1, w, 20, 500, rng.uniform(30, 45), ve * 0.95, stops=stop,
                        keep_out=[(xc - 10, xc + 10)])
    res = simulate(lay.paths, specs, NUM_STEPS)
    return _Draft(lay, res, ped)


def _dense_lane_change(rng, density):
    n = int(rng.integers(3, 5))
    lay = straight_road(n, speed_limit_mps=25.0)
    w = lay.lane_width_m
    spacing, v = {"low": ((45, 60), (20, 24)), "medium": ((28, 38), (14, 18)),
                  "high": ((18, 24), (7, 10))}[density]
    sp, vv = rng.uniform(*spacing), rng.uniform(*v)
    se = 200.0
    traffic = []
    for j in range(n):
        keep = [(se - 0.6 * sp, se + 0.6 * sp)] if j == 0 else []
        traffic += _lane_fill(rng, j, w, se - 100, se + min(450.0, 150.0 + 12.0 * vv), sp,
                              vv * (1 + 0.05 * j), keep_out=keep)
    lc_len = max(3.5 * vv, 20.0)

    def make(step):
        lc = None if step is None else (step, w, lc_len)
        return [_ego_spec("road", se, vv, vv * 1.05, d=0.0, lane_change=lc), *traffic]

    cands = _by_gap(lay, make, range(CURRENT + 5, CURRENT + 120, 3), w)
    res = _search(lay, make, cands, done_lc=True, max_decel=EXPERT_MAX_DECEL["dense_lane_change"])
    return None if res is None else _Draft(lay, res)


def _curve(rng, density):
    n = int(rng.integers(2, 4))
    radius = rng.uniform(80, 200)
    ang = rng.choice([-1, 1]) * rng.uniform(np.radians(60), np.radians(110))
    r_in = radius - (n - 1) * 3.5 if ang > 0 else radius
    lim = float(min(np.sqrt(2.0 * r_in), 22.0))
    lay = curve_road(n, radius, ang, speed_limit_mps=lim)
    w, k = lay.lane_width_m, int(rng.integers(n))
    v = 0.95 * lim
    se = lay.info["arc_s"][0] - rng.uniform(10, 40) - 2.0 * v  # enters the arc soon after "now"
    specs = [_ego_spec("road", se, v, v, d=k * w),
             _car(rng, "road", se + rng.uniform(40, 70), v, k * w)]
    for j in range(n):
        if j != k:
            specs += _lane_fill(rng, j, w, 0, 600, rng.uniform(35, 50), v * rng.uniform(0.9, 1.0),
                                keep_out=[(se - 12, se + 12)])
    return _Draft(lay, simulate(lay.paths, specs, NUM_STEPS))


_BUILDERS = {"free_road": _free_road, "stopped_vehicle": _stopped_vehicle,
             "lead_brake": _lead_brake,
             "cut_in": _cut_in, "merge_gap": _merge_gap, "unprotected_left": _unprotected_left,
             "pedestrian_crossing": _pedestrian_crossing, "dense_lane_change": _dense_lane_change,
             "curve": _curve}



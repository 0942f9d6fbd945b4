"""PDM-Closed candidate scorer and PLUTO's variant (spec NUPLAN_METRICS.md section 4).

Scores K ego candidates at once against forecast agent boxes, batched with numpy over
candidates, agents, time and corners (no Python loop per candidate-agent pair, unlike
tuplan_garage's ``pdm_scorer.py``):

    total = (no_collision x drivable_area x driving_direction [x PLUTO multipliers])
            x sum_i w_i term_i / sum_i w_i

    res = score_candidates(cands, scene, boxes, valid, speed, types, variant="pdm")
    best = int(np.argmax(res.total))
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import shapely

from diffusearch.geometry import box_corners
from diffusearch.metrics import _collision as col
from diffusearch.metrics import map_predicates as mp
from diffusearch.metrics._comfort import comfort_series, within_bounds
from diffusearch.types import AgentType, Scene

PROGRESS_DISTANCE_THRESHOLD_M = 0.1  # [m] below: nobody makes progress
STOPPED_SPEED_MPS = 5e-3  # [m/s] no TTC check below
MAX_OVERSPEED_MPS = 2.23  # [m/s]


@dataclass(frozen=True)
class ScorerVariant:
    """Constants of one scorer (PDM-Closed or PLUTO); see :data:`VARIANTS`."""

    name: str
    horizon_steps: int  # candidates are cut to this many steps [0.1 s]
    weights: dict  # {term: weight} of the weighted terms
    ttc_shift_steps: tuple[int, ...]  # ego shifted by v * k * dt, agents taken at t + k
    direction_thresholds_m: tuple[float, float]  # (-> 1 below the first, 0.5 below the second)
    direction_total: bool  # PLUTO: sum over all oncoming steps; PDM: worst contiguous run
    max_reverse_frames: int | None  # PLUTO: more frames with v < 0 -> direction 0
    pluto_multipliers: bool  # comfort fail x0.5, speed score < 0.5 x0.5, progress 0 if < 0.1 m
    skip_drivable_if_start_off: bool  # PLUTO corner case: all candidates off in frames 1-3


VARIANTS: dict[str, ScorerVariant] = {
    "pdm": ScorerVariant("pdm", 40, {"progress": 5.0, "ttc": 5.0, "comfort": 2.0},
                         (0, 3, 6, 9), (2.0, 6.0), False, None, False, False),
    "pluto": ScorerVariant("pluto", 80, {"progress": 5.0, "ttc": 5.0, "speed_limit": 2.0,
                                         "comfort": 2.0},
                           (2, 4, 6, 8), (4.0, 12.0), True, 5, True, True),
}


@dataclass(frozen=True)
class ScoreResult:
    """Scores of K candidates.

    Attributes:
        total: [K] final score in [0, 1].
        terms: {name: [K]} every multiplier and weighted term (unweighted values).
        multiplier: [K] product of the multiplicative terms (PLUTO's extra factors included).
        progress_m: [K] raw progress along the route centerline [m].
        at_fault_step: [K] first step (index into the candidates) of an at-fault collision, -1 if none.
        variant: "pdm" or "pluto".
    """

    total: np.ndarray
    terms: dict = field(default_factory=dict)
    multiplier: np.ndarray | None = None
    progress_m: np.ndarray | None = None
    at_fault_step: np.ndarray | None = None
    variant: str = "pdm"


def route_line(scene: Scene) -> shapely.LineString:
    """Centre polyline of ``scene.route`` (or, without a route, a 400 m line along the ego heading)."""
    pts = [np.asarray(scene.map.lanes[i].centerline, np.float64) for i in scene.route if i in scene.map.lanes]
    if not pts:
        x, y, h, _ = scene.ego_state
        d = np.array([np.cos(h), np.sin(h)])
        return shapely.LineString([np.array([x, y]) - 200 * d, np.array([x, y]) + 200 * d])
    xy = np.concatenate(pts)
    keep = np.concatenate([[True], np.hypot(*np.diff(xy, axis=0).T) > 1e-6])
    return shapely.LineString(xy[keep])


def _footprint(index: mp.LaneIndex, corners: np.ndarray, centers: np.ndarray, on_route: np.ndarray):
    """Lane-area flags of ego footprints, PDM's ``EgoAreaIndex``.

    Args:
        corners: [K, H, 4, 2]. centers: [K, H, 2]. on_route: [L] bool.
    Returns:
        multiple_lanes, non_drivable, oncoming: [K, H] bool; centre_limit: [K, H] [m/s] (NaN none).
    """
    k_n, h_n = centers.shape[:2]
    n_l = index.num_lanes
    g_n = k_n * h_n
    pi, li = mp.membership_pairs(index, corners.reshape(-1, 2))
    # distinct (footprint, lane) pairs with >= 1 corner, and how many corners each holds
    key, cnt = np.unique((pi // 4) * n_l + li, return_counts=True)
    lanes_hit = np.bincount(key // n_l, minlength=g_n)
    single = np.zeros(g_n, bool)
    single[key[cnt == 4] // n_l] = True  # one lane holds all four corners
    multiple = (lanes_hit > 1) & ~single
    flat = corners.reshape(-1, 2)
    non_da = ~shapely.intersects_xy(index.drivable, flat[:, 0], flat[:, 1]).reshape(g_n, 4).all(-1)
    ci, cl = mp.membership_pairs(index, centers.reshape(-1, 2))
    onc = np.ones(g_n, bool)
    onc[ci[on_route[cl]]] = False
    lim = np.full(g_n, -np.inf)
    np.maximum.at(lim, ci, np.nan_to_num(index.speed_limit[cl], nan=-np.inf))
    lim = np.where(np.isfinite(lim), lim, np.nan)
    shape = (k_n, h_n)
    return multiple.reshape(shape), non_da.reshape(shape), onc.reshape(shape), lim.reshape(shape)


def _collisions(boxes, rear, speed, in_bad_area, a_boxes, a_valid, a_speed, a_static, a_agent, box0):
    """no_collision [K], at-fault step [K], first contact step per pair [K, M] (H if none)."""
    k_n, h_n = boxes.shape[:2]
    init = a_valid[:, 0] & col.boxes_collide(box0[None], a_boxes[:, 0])  # [M] overlapping now
    hit = col.boxes_collide(boxes[:, None], a_boxes[None], mask=(a_valid & ~init[:, None])[None])
    any_hit = hit.any(-1)  # [K, M]
    first = np.where(any_hit, np.argmax(hit, -1), h_n)
    k_i, m_i = np.nonzero(any_hit)
    t_i = first[k_i, m_i]
    ctype = col.collision_type(speed[k_i, t_i], boxes[k_i, t_i], rear[k_i, t_i], a_boxes[m_i, t_i],
                               a_speed[m_i, t_i], a_static[m_i])
    fault = col.at_fault(ctype, ~in_bad_area[k_i, t_i])
    pair_score = np.where(a_agent[m_i], 0.0, 0.5)
    score = np.ones(k_n)
    np.minimum.at(score, k_i[fault], pair_score[fault])
    step = np.full(k_n, h_n)
    np.minimum.at(step, k_i[fault], t_i[fault])
    return score, np.where(step < h_n, step, -1), first


def _ttc(boxes, rear, speed, in_bad_area, a_boxes, a_valid, first, shifts, dt_s):
    """[K] 1 unless a shifted ego box hits a relevant agent at t + shift (PDM's binary TTC)."""
    k_n, h_n = boxes.shape[:2]
    ok = np.ones(k_n)
    heading = boxes[..., 2]
    direction = np.stack([np.cos(heading), np.sin(heading)], -1)  # [K, H, 2]
    moving = speed >= STOPPED_SPEED_MPS
    for s in shifts:  # 4 shifts; everything else is an array axis
        if s >= h_n:
            continue
        e = boxes[:, :h_n - s].copy()
        e[..., :2] += (speed[:, :h_n - s] * s * dt_s)[..., None] * direction[:, :h_n - s]
        ag = a_boxes[:, s:]  # [M, H - s, 5] agents at t + s
        t_idx = np.arange(h_n - s)
        alive = a_valid[None, :, s:] & (t_idx[None, None] < first[..., None])  # [K, M, H - s]
        hit = col.boxes_collide(e[:, None], ag[None], mask=alive & moving[:, None, :h_n - s])
        k_i, m_i, t_i = np.nonzero(hit)
        # relevance as tuplan_garage: the agent's *current* centre against the ego rear axle
        theta = col.relative_angle(rear[k_i, t_i], heading[k_i, t_i], a_boxes[m_i, t_i, :2])
        rel = (theta < col.AHEAD_RAD) | (in_bad_area[k_i, t_i] & (theta <= col.BEHIND_RAD))
        ok[k_i[rel]] = 0.0
    return ok


def _direction(disp, oncoming, speed, v: ScorerVariant):
    """Driving-direction multiplier [K] from per-step displacement [K, H] while oncoming."""
    d = np.where(oncoming, disp, 0.0)
    if v.direction_total:
        worst = d.sum(-1)
    else:  # largest sum over a contiguous oncoming run
        c = np.cumsum(d, -1)
        base = np.maximum.accumulate(np.where(oncoming, 0.0, c), axis=-1)
        worst = (c - base).max(-1) if d.shape[-1] else np.zeros(d.shape[0])
    lo, hi = v.direction_thresholds_m
    out = np.where(worst < lo, 1.0, np.where(worst < hi, 0.5, 0.0))
    if v.max_reverse_frames is not None:
        out[(speed < 0).sum(-1) > v.max_reverse_frames] = 0.0
    return out


def _comfort(full: np.ndarray, dt_s: float) -> np.ndarray:
    """[K] 1 if the candidate (with its start state, [K, H+1, 4]) passes the six bounds."""
    v = full[..., 3]
    a_x = np.gradient(v, dt_s, axis=-1)
    omega = np.gradient(np.unwrap(full[..., 2], axis=-1), dt_s, axis=-1)
    a_y = v * omega
    n = full.shape[1]
    ok = within_bounds(comfort_series(a_x, a_y, np.hypot(a_x, a_y), full[..., 2], dt_s,
                                      accel_window=n, jerk_window=n))
    return np.all(np.stack(list(ok.values())), 0).astype(np.float64)


def score_candidates(candidates: np.ndarray, scene: Scene, agent_boxes: np.ndarray,
                     agent_valid: np.ndarray, agent_speed: np.ndarray, agent_type: np.ndarray,
                     variant: Literal["pdm", "pluto"] = "pdm",
                     route_centerline: np.ndarray | None = None) -> ScoreResult:
    """Score ego candidates with the PDM-Closed (or PLUTO) scorer.

    Args:
        candidates: [K, T, 4] ego centre states at steps 1..T after ``scene.current``.
        scene: gives the map, route, vehicle, current ego state and dt.
        agent_boxes: [M, T', 5] forecast agent boxes on the same steps (T' >= horizon, else
            padded as invalid). agent_valid: [M, T'] bool. agent_speed: [M, T'] |v| [m/s].
        agent_type: [M] int AgentType (STATIC = static object).
        variant: "pdm" (4 s, progress 5 / TTC 5 / comfort 2) or "pluto" (8 s, + speed limit 2).
        route_centerline: optional [P, 2] polyline for the progress term (PDM-Closed passes
            its own reference path); default: the centerlines of ``scene.route``.
    Returns:
        :class:`ScoreResult` (``total`` [K] and per-term scores).
    """
    if variant not in VARIANTS:
        raise ValueError(f"score_candidates: variant {variant!r} not in {sorted(VARIANTS)}")
    v = VARIANTS[variant]
    cand = np.asarray(candidates, np.float64)
    if cand.ndim != 3 or cand.shape[-1] != 4 or cand.shape[0] == 0 or cand.shape[1] < 2:
        raise ValueError(f"score_candidates: candidates shape {cand.shape}, expected [K>=1, T>=2, 4]")
    h_n = min(v.horizon_steps, cand.shape[1])
    cand = cand[:, :h_n]
    a_boxes = np.asarray(agent_boxes, np.float64)
    m_n = int(a_boxes.shape[0]) if a_boxes.size else 0
    if m_n and (a_boxes.ndim != 3 or a_boxes.shape[-1] != 5):
        raise ValueError(f"score_candidates: agent_boxes shape {a_boxes.shape}, expected [M, T, 5]")
    if m_n == 0:
        a_boxes, a_valid = np.zeros((0, h_n, 5)), np.zeros((0, h_n), bool)
        a_speed, a_type = np.zeros((0, h_n)), np.zeros(0, np.int64)
    else:
        a_valid = np.asarray(agent_valid, bool)
        a_speed = np.abs(np.asarray(agent_speed, np.float64))
        a_type = np.asarray(agent_type, np.int64).reshape(-1)
        for name, a in (("agent_valid", a_valid), ("agent_speed", a_speed)):
            if a.shape != a_boxes.shape[:2]:
                raise ValueError(f"score_candidates: {name} shape {a.shape}, expected {a_boxes.shape[:2]}")
        if a_type.shape != (m_n,):
            raise ValueError(f"score_candidates: agent_type shape {a_type.shape}, expected {(m_n,)}")
        pad = max(0, h_n - a_boxes.shape[1])  # forecasts shorter than the horizon: invalid
        a_boxes = np.pad(a_boxes, ((0, 0), (0, pad), (0, 0)), mode="edge")[:, :h_n]
        a_boxes[..., 3:] = np.maximum(a_boxes[..., 3:], 1e-3)
        a_valid = np.pad(a_valid, ((0, 0), (0, pad)))[:, :h_n]
        a_speed = np.pad(a_speed, ((0, 0), (0, pad)))[:, :h_n]
    a_static = a_type == AgentType.STATIC
    a_speed = np.where(a_static[:, None], 0.0, a_speed)
    index = mp.lane_index(scene.map)
    veh, dt_s = scene.vehicle, float(scene.dt_s)
    state0 = np.asarray(scene.ego_state, np.float64)
    k_n = cand.shape[0]
    # 1. ego footprints and lane-area flags
    size = np.broadcast_to([veh.length_m, veh.width_m], (k_n, h_n, 2))
    boxes = np.concatenate([cand[..., :3], size], -1)
    corners = box_corners(boxes)
    rear = cand[..., :2] - veh.rear_axle_to_center_m * np.stack([np.cos(cand[..., 2]), np.sin(cand[..., 2])], -1)
    on_route = np.zeros(index.num_lanes, bool)
    route_rows = [index.pos[i] for i in scene.route if i in index.pos]
    on_route[np.isin(index.roadblock, index.roadblock[route_rows])] = True
    if not route_rows:
        on_route[:] = True  # no route: nothing counts as oncoming
    multiple, non_da, oncoming, lim = _footprint(index, corners, cand[..., :2], on_route)
    bad_area = multiple | non_da
    # 2. multiplicative terms
    box0 = np.array([*state0[:3], veh.length_m, veh.width_m])
    nc, fault_step, first = _collisions(boxes, rear, cand[..., 3], bad_area, a_boxes, a_valid, a_speed,
                                        a_static, ~a_static, box0)
    dac = np.where(non_da.any(-1), 0.0, 1.0)
    if v.skip_drivable_if_start_off and non_da[:, :3].any(-1).all():
        dac[:] = 1.0
    full = np.concatenate([np.broadcast_to(state0, (k_n, 1, 4)), cand], 1)  # [K, H+1, 4]
    disp = np.hypot(*np.diff(full[..., :2], axis=1).transpose(2, 0, 1))
    ddc = _direction(disp, oncoming, cand[..., 3], v)
    terms = {"no_collision": nc, "drivable_area": dac, "driving_direction": ddc}
    mult = nc * dac * ddc
    # 3. weighted terms
    terms["ttc"] = _ttc(boxes, rear, cand[..., 3], bad_area, a_boxes, a_valid, first, v.ttc_shift_steps, dt_s)
    terms["comfort"] = _comfort(full, dt_s)
    if "speed_limit" in v.weights:
        over = np.where(np.isfinite(lim) & (lim > 0), np.maximum(0.0, cand[..., 3] - np.nan_to_num(lim)), 0.0)
        terms["speed_limit"] = np.clip(1.0 - over.sum(-1) / (MAX_OVERSPEED_MPS * h_n), 0.0, None)
    if v.pluto_multipliers:
        mult = mult * np.where(terms["comfort"] == 0, 0.5, 1.0) * np.where(terms["speed_limit"] < 0.5, 0.5, 1.0)
    if route_centerline is not None:
        rc = np.asarray(route_centerline, np.float64)
        if rc.ndim != 2 or rc.shape[0] < 2 or rc.shape[1] != 2:
            raise ValueError(f"score_candidates: route_centerline shape {rc.shape}, expected [P>=2, 2]")
        line = shapely.LineString(rc)
    else:
        line = route_line(scene)
    start = shapely.line_locate_point(line, shapely.Point(*state0[:2]))
    end = shapely.line_locate_point(line, shapely.points(cand[:, -1, :2]))
    progress_m = np.maximum(end - start, 0.0)
    raw = progress_m * mult
    if raw.max() > PROGRESS_DISTANCE_THRESHOLD_M:
        prog = raw / raw.max()
        if v.pluto_multipliers:
            prog[progress_m < PROGRESS_DISTANCE_THRESHOLD_M] = 0.0
    else:
        prog = mult.copy() if v.pluto_multipliers else np.where(mult == 0, 0.0, 1.0)
    terms["progress"] = prog
    wsum = sum(v.weights.values())
    weighted = sum(w * terms[k] for k, w in v.weights.items()) / wsum
    return ScoreResult(total=mult * weighted, terms=terms, multiplier=mult, progress_m=progress_m,
                       at_fault_step=fault_step, variant=variant)

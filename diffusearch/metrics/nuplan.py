"""nuPlan closed-loop score (CLS) of a :class:`~diffusearch.types.Rollout`.

One function per metric (spec ``/work/shared/docs/NUPLAN_METRICS.md`` sections 0-2), all fed by
one prepared :class:`_Episode` (boxes, rear-axle poses, lane membership computed once).
Array work is vectorised over time, agents and corners; only the metrics that nuPlan defines
sequentially (route continuity, driving direction, progress along the route) loop over time.

    scores = run_metrics(rollout)            # {metric: value, ..., "score": CLS of the scenario}
    report = evaluate(rollout)               # .scores and .details (collisions, TTC, ...)
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import shapely

from diffusearch.geometry import box_corners
from diffusearch.metrics import _collision as col
from diffusearch.metrics._comfort import comfort_series, within_bounds
from diffusearch.metrics import map_predicates as mp
from diffusearch.types import AgentType, Rollout

MULTIPLIERS = ("no_ego_at_fault_collisions", "drivable_area_compliance",
               "ego_is_making_progress", "driving_direction_compliance")
WEIGHTS = {"ego_progress_along_expert_route": 5.0, "time_to_collision_within_bound": 5.0,
           "speed_limit_compliance": 4.0, "ego_is_comfortable": 2.0}
METRIC_NAMES = MULTIPLIERS + tuple(WEIGHTS)

TTC_STEP_S, TTC_HORIZON_S, TTC_LEAST_MIN_S = 0.1, 3.0, 0.95
TTC_STOPPED_MPS = 5e-3
MAX_OVERSPEED_MPS = 2.23


@dataclass(frozen=True)
class MetricsConfig:
    """Options of :func:`evaluate`.

    Attributes:
        lateral_accel: "bicycle" = v * yaw rate of the executed path (stricter than nuPlan);
            "nuplan" = 0, what nuPlan's simulator stores (its rear acceleration is (a, 0)).
        drivable_tolerance_m: drivable_area_compliance tolerance [m].
        open_map_ends: drivable_area_compliance counts the road continued past the lanes that the
            recording's window cuts off (:func:`~diffusearch.map_index.planning_area`) as
            drivable, as a nuPlan map, which does not end, would; False: the map as recorded, on
            which driving on past the window's edge is off-road.
        min_progress_ratio: ego_is_making_progress threshold.
        progress_threshold_m: score_progress_threshold of ego_progress_along_expert_route [m].
    """

    lateral_accel: Literal["bicycle", "nuplan"] = "bicycle"
    drivable_tolerance_m: float = 0.3
    open_map_ends: bool = True
    min_progress_ratio: float = 0.2
    progress_threshold_m: float = 2.0

    def __post_init__(self):
        if self.lateral_accel not in ("bicycle", "nuplan"):
            raise ValueError(f"MetricsConfig.lateral_accel: {self.lateral_accel!r} not in (bicycle, nuplan)")


@dataclass(frozen=True)
class MetricsReport:
    """``scores``: every CLS component and ``"score"``; ``details``: diagnostics (JSON-able)."""

    scores: dict[str, float]
    details: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class _Episode:
    """Everything the metrics share, time axis T, N agents (map frame)."""

    index: mp.LaneIndex
    dt_s: float
    ego: np.ndarray  # [T, 4] centre states
    rear: np.ndarray  # [T, 2] rear-axle positions
    boxes: np.ndarray  # [T, 5] ego boxes
    corners: np.ndarray  # [T, 4, 2] FL RL RR FR
    driven: list  # T arrays of lane rows (centre route, with continuity)
    corner_route: np.ndarray  # [T, 4, L] bool
    in_lane: np.ndarray  # [T] bool
    in_intersection: np.ndarray  # [T] bool (rear axle)
    a_boxes: np.ndarray  # [N, T, 5]
    a_valid: np.ndarray  # [N, T]
    a_speed: np.ndarray  # [N, T] |v| (0 for static objects)
    a_type: np.ndarray  # [N]
    a_ids: np.ndarray  # [N]

    @property
    def speed(self) -> np.ndarray:
        """[T] signed speed (negative: reversing)."""
        return self.ego[:, 3]

    @property
    def speed_abs(self) -> np.ndarray:
        """[T] |speed|: what the devkit's TTC projection, overspeed and collision energy use."""
        return np.abs(self.ego[:, 3])


def _prepare(r: Rollout) -> _Episode:
    ego = np.asarray(r.ego, np.float64)
    if ego.ndim != 2 or ego.shape[1] != 4 or ego.shape[0] < 2:
        raise ValueError(f"Rollout({r.scene_name}).ego: shape {ego.shape}, expected [T>=2, 4]")
    if not np.all(np.isfinite(ego)):
        raise ValueError(f"Rollout({r.scene_name}).ego: contains NaN or inf")
    t_n = ego.shape[0]
    if r.agents.num_agents and r.agents.num_steps < t_n:
        raise ValueError(f"Rollout({r.scene_name}).agents: {r.agents.num_steps} steps < ego's {t_n}")
    index = mp.lane_index(r.map)
    v = r.vehicle
    c, s = np.cos(ego[:, 2]), np.sin(ego[:, 2])
    rear = ego[:, :2] - v.rear_axle_to_center_m * np.stack([c, s], -1)
    boxes = np.concatenate([ego[:, :3], np.tile([[v.length_m, v.width_m]], (t_n, 1))], -1)
    corners = box_corners(boxes)
    croute = mp.corners_route(index, corners)
    ag = r.agents.window(0, t_n) if r.agents.num_agents else type(r.agents).empty(t_n, r.dt_s)
    static = ag.agent_type == AgentType.STATIC
    hyp = np.hypot(ag.vx, ag.vy)
    a_speed = np.where(static[:, None], 0.0, np.where(hyp > 0, hyp, np.abs(ag.speed)))
    return _Episode(index=index, dt_s=float(r.dt_s), ego=ego, rear=rear, boxes=boxes,
                    corners=corners, driven=mp.driven_route(index, ego[:, :2]),
                    corner_route=croute, in_lane=mp.in_lane(index, croute),
                    in_intersection=mp.in_intersection(index, rear),
                    a_boxes=ag.boxes().reshape(ag.num_agents, t_n, 5),
                    a_valid=ag.valid.astype(bool), a_speed=a_speed,
                    a_type=ag.agent_type.astype(np.int64), a_ids=ag.ids)


# ----------------------------------------------------------------------------- 2.1 collisions
def no_ego_at_fault_collisions(ep: _Episode) -> tuple[float, dict]:
    """Score {0, 0.5, 1} and the collision records (first contact per track only)."""
    hit = ep.a_valid & col.boxes_collide(ep.boxes[None], ep.a_boxes)  # [N, T]
    n_i = np.flatnonzero(hit.any(1))
    t_i = np.argmax(hit[n_i], 1) if n_i.size else np.zeros(0, np.int64)
    ctype = col.collision_type(ep.speed[t_i], ep.boxes[t_i], ep.rear[t_i], ep.a_boxes[n_i, t_i],
                               ep.a_speed[n_i, t_i], ep.a_type[n_i] == AgentType.STATIC)
    fault = col.at_fault(ctype, ep.in_lane[t_i])
    cat = col.category_of(ep.a_type[n_i])
    counts = np.bincount(cat[fault], minlength=3)
    score = float(np.prod(np.maximum(0.0, 1.0 - counts / (col.CATEGORY_K + 1))))
    dv = col.delta_v(ep.speed_abs[t_i], ep.boxes[t_i, 2], ep.a_speed[n_i, t_i], ep.a_boxes[n_i, t_i, 2])
    order = np.argsort(t_i, kind="stable")
    records = [{"track_id": int(ep.a_ids[n_i[k]]), "step": int(t_i[k]),
                "type": col.CollisionType(int(ctype[k])).name, "at_fault": bool(fault[k]),
                "category": col.Category(int(cat[k])).name, "delta_v_mps": float(dv[k])}
               for k in order]
    first = np.full(len(ep.a_ids), np.iinfo(np.int64).max, np.int64)
    first[n_i] = t_i
    return score, {"collisions": records, "first_collision_step": int(t_i.min()) if t_i.size else None,
                   "collided_track_ids": [r["track_id"] for r in records],
                   "at_fault_steps": sorted({int(t) for t in t_i[fault]}),
                   "_first_step_per_track": first}


# ----------------------------------------------------------------------------- 2.2 drivable area
def drivable_area_compliance(ep: _Episode, tolerance_m: float = 0.3,
                             open_ends: bool = True) -> tuple[float, dict]:
    """0 if a corner off every lane and off the drivable area is >= tolerance from both
    (``open_ends``: the drivable area continued past the map's cut-off lane ends)."""
    outside = ~ep.corner_route.any(-1) & ~mp.in_drivable_area(ep.index, ep.corners, open_ends)
    t_i, c_i = np.nonzero(outside)
    if t_i.size == 0:
        return 1.0, {"first_violation_step": None, "max_violation_m": 0.0,
                     "corners_in_drivable_area": True}
    pts = shapely.points(ep.corners[t_i, c_i])
    pk = np.array([k for k, t in enumerate(t_i) for _ in ep.driven[t]], np.int64)
    pl = np.array([lane for t in t_i for lane in ep.driven[t]], np.int64)
    d_lane = np.full(t_i.size, np.inf)
    if pk.size:
        np.minimum.at(d_lane, pk, shapely.distance(ep.index.polygons[pl], pts[pk]))
    d_da = shapely.distance(ep.index.drivable_area(open_ends), pts)
    d_da = np.where(np.isfinite(d_da), d_da, np.inf)
    viol = (d_lane >= tolerance_m) & (d_da >= tolerance_m)
    first = int(t_i[viol].min()) if viol.any() else None
    return float(not viol.any()), {"first_violation_step": first,
                                   "max_violation_m": float(np.minimum(d_lane, d_da).max()),
                                   "corners_in_drivable_area": False}


# ----------------------------------------------------------------------------- 2.3 direction
def driving_direction_compliance(ep: _Episode) -> tuple[float, dict]:
    """1 / 0.5 / 0 for a max backward progress over any 1 s window < 2 m / < 6 m / more."""
    first = np.array([r[0] if r.size else -1 for r in ep.driven], np.int64)
    has = first >= 0
    d = np.zeros(len(first))
    if has.any():
        d[has] = shapely.line_locate_point(ep.index.centerlines[first[has]],
                                           shapely.points(ep.ego[has, :2]))
    prog = np.zeros(len(first))
    prev_id = int(first[0]) if has[0] else None
    prev_d = None
    for t in range(len(first)):  # nuPlan's sequential bookkeeping
        if not has[t]:
            continue
        if prev_id is not None and first[t] == prev_id:
            dist = d[t]
            prog[t] = dist - prev_d if (prev_d is not None and dist) else 0.0
        else:
            dist, prev_d, prev_id = None, None, int(first[t])
        prev_d = dist
    n = int(1e6 / round(ep.dt_s * 1e6))
    cs = np.concatenate([[0.0], np.cumsum(prog)])
    i = np.arange(len(prog))
    windows = cs[i + 1] - cs[np.maximum(0, i - n)]
    m = abs(min(windows.min(), 0.0))
    score = 1.0 if m < 2.0 else (0.5 if m < 6.0 else 0.0)
    return score, {"max_backward_m": float(m)}


# ----------------------------------------------------------------------------- 2.4/2.5 progress
def _route_pairs(index: mp.LaneIndex, expert_xy: np.ndarray) -> list[tuple[int, int]]:
    """(roadblock, lane row) pairs along the expert route, consecutive repeats dropped."""
    simplified: list[np.ndarray] = []
    for r in mp.driven_route(index, expert_xy):
        if r.size and (not simplified or not np.isin(simplified[-1], r).any()):
            simplified.append(r)
    pairs: list[tuple[int, int]] = []
    for r in simplified:
        rb = int(index.roadblock[r[0]])
        if not pairs or pairs[-1][0] != rb:
            pairs.append((rb, int(r[0])))
    return pairs


def _progress_along(index: mp.LaneIndex, pairs, xy: np.ndarray) -> float:
    """nuPlan ``PerFrameProgressAlongRouteComputer``: summed progress [m] of poses ``[T, 2]``."""
    polys = index.roadblock_polygons[[p[0] for p in pairs]]
    lines = index.centerlines[[p[1] for p in pairs]]
    inside = np.zeros((xy.shape[0], len(pairs)), bool)
    pi, ri = mp.points_in_polygons(polys, shapely.bounds(polys), xy)
    inside[pi, ri] = True

    # every projection the sequential walk can need, in two vectorised calls
    d_pose = shapely.line_locate_point(lines[None, :], shapely.points(xy)[:, None])  # [T, R]
    coords = [shapely.get_coordinates(ln) for ln in lines]
    ends = shapely.points(np.array([[c[0], c[-1]] for c in coords]))  # [R, 2] first, last
    d_first = shapely.line_locate_point(lines[:, None], ends[None, :, 0])  # [R line, R point]
    d_last = shapely.line_locate_point(lines[:, None], ends[None, :, 1])
    length = shapely.length(lines)

    cur, total = 0, 0.0
    prev_d = d_pose[0, 0]
    for t in range(1, xy.shape[0]):  # sequential by definition
        if inside[t, cur]:
            total += d_pose[t, cur] - prev_d
            prev_d = d_pose[t, cur]
            continue
        nxt, skipped, skipped_prog = cur + 1, None, 0.0
        while nxt < len(pairs):
            if inside[t, nxt]:
                # rest of the previous centreline + progress on the new one from the previous end
                total += (length[cur] - prev_d) + (d_pose[t, nxt] - d_last[nxt, cur]) + skipped_prog
                cur, prev_d = nxt, d_pose[t, nxt]
                break
            if nxt == len(pairs) - 1:
                break
            prev = skipped if skipped is not None else cur
            skipped = nxt
            nxt += 1
            skipped_prog += d_first[skipped, nxt] - d_last[skipped, prev]
    return float(total)


def ego_progress_along_expert_route(ep: _Episode, expert_xy: np.ndarray,
                                    threshold_m: float = 2.0) -> tuple[float, dict]:
    """Ratio of ego to expert progress along the expert's roadblocks, in [0, 1]."""
    pairs = _route_pairs(ep.index, expert_xy)
    if not pairs or expert_xy.shape[0] < 1:
        return 1.0, {"ego_progress_m": None, "expert_progress_m": None, "route_roadblocks": 0}
    p_ego = _progress_along(ep.index, pairs, ep.ego[:, :2])
    p_exp = _progress_along(ep.index, pairs, expert_xy)
    ratio = 0.0 if p_ego < -threshold_m else min(1.0, max(p_ego, threshold_m) / max(p_exp, threshold_m))
    return float(ratio), {"ego_progress_m": p_ego, "expert_progress_m": p_exp,
                          "route_roadblocks": len(pairs)}


# ----------------------------------------------------------------------------- 2.6 TTC
def _shift(boxes: np.ndarray, delta: np.ndarray, k) -> np.ndarray:
    """Boxes [..., 5] moved by k * delta ([..., 2]), broadcasting k."""
    xy = boxes[..., :2] + np.asarray(k, np.float64)[..., None] * delta
    rest = np.broadcast_to(boxes[..., 2:], xy.shape[:-1] + (3,))
    return np.concatenate([xy, rest], -1)


def time_to_collision_within_bound(ep: _Episode, first_collision: np.ndarray,
                                   at_fault_steps: list[int]) -> tuple[float, dict]:
    """1 iff TTC > 0.95 s at every step (constant-velocity projection, nuPlan rules)."""
    t_n = ep.ego.shape[0]
    alive = ep.a_valid & (np.arange(t_n)[None] < first_collision[:, None])
    theta = col.relative_angle(ep.rear[None], ep.ego[None, :, 2], ep.a_boxes[..., :2])
    lateral = (~ep.in_lane | ep.in_intersection)[None]
    cand = alive & ((theta < col.AHEAD_RAD) | (lateral & (theta <= col.BEHIND_RAD)))
    cand &= (ep.speed_abs > TTC_STOPPED_MPS)[None]
    heading = ep.ego[:, 2]
    de = (ep.speed_abs * TTC_STEP_S)[:, None] * np.stack([np.cos(heading), np.sin(heading)], -1)
    ah = ep.a_boxes[..., 2]
    do = (ep.a_speed * TTC_STEP_S)[..., None] * np.stack([np.cos(ah), np.sin(ah)], -1)
    n_i, t_i = np.nonzero(cand)
    ratio = TTC_HORIZON_S / TTC_STEP_S
    e_el, a_el = _shift(ep.boxes[t_i], de[t_i], ratio / 2), _shift(ep.a_boxes[n_i, t_i], do[n_i, t_i], ratio / 2)
    e_el[:, 3] += np.hypot(*de[t_i].T) * ratio
    a_el[:, 3] += np.hypot(*do[n_i, t_i].T) * ratio
    rel = col.boxes_collide(e_el, a_el)
    n_i, t_i = n_i[rel], t_i[rel]
    taus = np.arange(TTC_STEP_S, TTC_HORIZON_S, TTC_STEP_S)
    k = np.arange(1, len(taus) + 1, dtype=np.float64)[None, :]  # [1, K]
    hit = col.boxes_collide(_shift(ep.boxes[t_i][:, None], de[t_i][:, None], k),
                            _shift(ep.a_boxes[n_i, t_i][:, None], do[n_i, t_i][:, None], k))
    pair_ttc = np.where(hit.any(1), taus[np.argmax(hit, 1)], np.inf)
    ttc = np.full(t_n, np.inf)
    np.minimum.at(ttc, t_i, pair_ttc)
    ttc[np.asarray(at_fault_steps, np.int64)] = 0.0
    bad = np.flatnonzero(ttc <= TTC_LEAST_MIN_S)
    return float(bad.size == 0), {"min_ttc_s": float(ttc.min()),
                                  "first_ttc_violation_step": int(bad[0]) if bad.size else None}


# ----------------------------------------------------------------------------- 2.7 speed limit
def _route_speed_limits(ep: _Episode) -> np.ndarray:
    """[T] limit [m/s] of the centre route (NaN: none); on connectors the max of their
    predecessors' and successors' limits, NaN if any of them has none (nuPlan devkit)."""
    idx = ep.index
    lim = idx.speed_limit
    nb = (idx.succ + idx.succ.T).tocsr()
    out = np.full(len(ep.driven), np.nan)
    for t, r in enumerate(ep.driven):  # ragged per step; tiny arrays
        if r.size == 0:
            continue
        if not idx.is_connector[r[0]]:
            out[t] = lim[r[0]]
            continue
        neigh = np.unique(np.concatenate([nb.indices[nb.indptr[i]:nb.indptr[i + 1]] for i in r]))
        if neigh.size == 0:  # deviation: a connector without neighbours -> its own limit
            own = lim[r][np.isfinite(lim[r])]
            out[t] = own.max() if own.size else np.nan
            continue
        vals = lim[neigh]
        # the devkit counts no overspeed unless every neighbour has a (non-zero) limit
        out[t] = vals.max() if np.all(np.isfinite(vals) & (vals > 0)) else np.nan
    return out


def speed_limit_compliance(ep: _Episode) -> tuple[float, dict]:
    """1 - sum(overspeed * dt) / (2.23 m/s * duration), clipped at 0; 1 without violation."""
    lim = _route_speed_limits(ep)
    ok = np.isfinite(lim) & (lim > 0)
    over = np.where(ok, np.maximum(0.0, ep.speed_abs - np.where(ok, lim, 0.0)), 0.0)
    if not (over > 0).any():
        return 1.0, {"max_overspeed_mps": 0.0}
    duration = (len(over) - 1) * ep.dt_s
    score = max(0.0, 1.0 - over.sum() * ep.dt_s / (MAX_OVERSPEED_MPS * duration))
    return float(score), {"max_overspeed_mps": float(over.max())}


# ----------------------------------------------------------------------------- 2.8 comfort
def ego_is_comfortable(ep: _Episode, accel_mps2: np.ndarray, rear_to_center_m: float,
                       lateral: str = "bicycle") -> tuple[float, dict]:
    """1 iff all six SG-smoothed series stay strictly within nuPlan's bounds.

    Args:
        accel_mps2: [T] executed longitudinal (rear-axle) acceleration [m/s^2].
        rear_to_center_m: d of the devkit's centre-acceleration formula [m].
        lateral: "bicycle" (a_y = v * yaw rate) or "nuplan" (a_y = 0).
    """
    heading = ep.ego[:, 2]
    omega = np.gradient(np.unwrap(heading), ep.dt_s)  # rear-axle yaw rate of the executed path
    alpha = np.gradient(omega, ep.dt_s)
    a_x = np.asarray(accel_mps2, np.float64)
    a_y = ep.speed * omega if lateral == "bicycle" else np.zeros_like(a_x)
    d = rear_to_center_m
    lon_c = a_x + d * omega ** 2 + d * alpha  # devkit centre formula, reproduced as is
    series = comfort_series(lon_c, a_y, np.hypot(a_x, a_y), heading, ep.dt_s)
    ok = within_bounds(series)
    return float(all(ok.values())), {"comfort": {k: bool(v) for k, v in ok.items()},
                                     "comfort_max_abs": {k: float(np.abs(v).max()) for k, v in series.items()}}


# ----------------------------------------------------------------------------- entry points
def scenario_score(metrics: dict[str, float]) -> float:
    """CLS of one scenario: (product of multipliers) x (weighted mean of the weighted metrics)."""
    missing = [k for k in METRIC_NAMES if k not in metrics]
    if missing:
        raise KeyError(f"scenario_score: metrics missing {missing}")
    mult = float(np.prod([metrics[k] for k in MULTIPLIERS]))
    wsum = sum(WEIGHTS.values())
    return mult * sum(w * metrics[k] for k, w in WEIGHTS.items()) / wsum if wsum else 0.0


def evaluate(rollout: Rollout, config: MetricsConfig = MetricsConfig()) -> MetricsReport:
    """All CLS components, the scenario score and diagnostics of one rollout."""
    ep = _prepare(rollout)
    s: dict[str, float] = {}
    det: dict[str, Any] = {"steps": int(ep.ego.shape[0]), "in_lane_fraction": float(ep.in_lane.mean())}
    s["no_ego_at_fault_collisions"], c = no_ego_at_fault_collisions(ep)
    first = c.pop("_first_step_per_track")
    det.update(c)
    s["drivable_area_compliance"], d = drivable_area_compliance(
        ep, config.drivable_tolerance_m, config.open_map_ends)
    det.update(d)
    s["driving_direction_compliance"], d = driving_direction_compliance(ep)
    det.update(d)
    expert = np.asarray(rollout.expert, np.float64)[np.asarray(rollout.expert_valid, bool)]
    s["ego_progress_along_expert_route"], d = ego_progress_along_expert_route(
        ep, expert[:, :2], config.progress_threshold_m)
    det.update(d)
    s["ego_is_making_progress"] = float(s["ego_progress_along_expert_route"] >= config.min_progress_ratio)
    s["time_to_collision_within_bound"], d = time_to_collision_within_bound(ep, first, det["at_fault_steps"])
    det.update(d)
    s["speed_limit_compliance"], d = speed_limit_compliance(ep)
    det.update(d)
    accel = np.asarray(rollout.ego_accel, np.float64)
    if accel.shape != (ep.ego.shape[0],):
        raise ValueError(f"Rollout({rollout.scene_name}).ego_accel: shape {accel.shape}, expected {(ep.ego.shape[0],)}")
    s["ego_is_comfortable"], d = ego_is_comfortable(ep, accel, rollout.vehicle.rear_axle_to_center_m,
                                                    config.lateral_accel)
    det.update(d)
    scores = {k: float(s[k]) for k in METRIC_NAMES}
    scores["score"] = scenario_score(scores)
    return MetricsReport(scores=scores, details=det)


def run_metrics(rollout: Rollout, config: MetricsConfig = MetricsConfig()) -> dict[str, float]:
    """{metric: value} for every CLS component plus ``"score"`` (see :func:`evaluate`)."""
    return evaluate(rollout, config).scores


def metric_details(rollout: Rollout, config: MetricsConfig = MetricsConfig()) -> dict[str, Any]:
    """Diagnostics only: collisions (step, track, type, fault), min TTC, violations, progress."""
    return evaluate(rollout, config).details

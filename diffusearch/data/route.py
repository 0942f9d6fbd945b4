"""Map matching of a recorded path to a lane sequence (the scene's route)."""

from __future__ import annotations

import numpy as np
import shapely

from diffusearch import map_index
from diffusearch.dynamics import wrap_angle
from diffusearch.types import Map

_SUBSAMPLE = 5  # match every 5th state (0.5 s)


def _index(m: Map):
    """Cached (STRtree of lane polygons, lane ids [L], centre lines as shapely LineStrings [L])."""
    cache = map_index.derived(m)
    if "data_route_index" not in cache:
        ids = list(m.lanes)
        polys = [map_index.lane_polygons(m)[i] for i in ids]
        lines = [shapely.LineString(m.lanes[i].centerline) for i in ids]
        cache["data_route_index"] = (shapely.STRtree(polys), np.array(ids), np.asarray(lines))
    return cache["data_route_index"]


def match_lanes(m: Map, states: np.ndarray, valid: np.ndarray) -> list[int]:
    """Lanes a path drives through, in order (consecutive duplicates removed).

    Args:
        states: [T, 4] centre states; valid: [T] bool.
    Every 0.5 s the lanes containing the point whose centre-line direction is within 90 deg
    of the heading are candidates; the sequence is decoded by :func:`_viterbi` (heading error
    + a cost for leaving the lane that is low along the lane graph, high for jumps).
    """
    idx = np.nonzero(valid)[0][::_SUBSAMPLE]
    if idx.size == 0 or not m.lanes:
        return []
    tree, ids, lines = _index(m)
    pts = shapely.points(states[idx, 0], states[idx, 1])
    pi, li = tree.query(pts, predicate="intersects")
    if pi.size == 0:
        return []
    # lane direction at the projection of each (point, lane) pair, vectorised
    s = shapely.line_locate_point(lines[li], pts[pi])
    a = shapely.line_interpolate_point(lines[li], np.maximum(s - 0.5, 0.0))
    b = shapely.line_interpolate_point(lines[li], s + 0.5)
    d = shapely.get_coordinates(b) - shapely.get_coordinates(a)
    err = np.abs(wrap_angle(np.arctan2(d[:, 1], d[:, 0]) - states[idx[pi], 2]))
    ok = err < np.pi / 2
    pi, li, err = pi[ok], li[ok], err[ok]
    points = [(ids[li[pi == k]], err[pi == k]) for k in np.unique(pi)]
    return _viterbi(m, points)


# transition costs of the lane sequence decoder (heading errors are in rad)
_COST_SUCCESSOR, _COST_ADJACENT, _COST_TWO_HOP, _COST_JUMP = 0.1, 0.3, 0.6, 3.0


def _transition(m: Map, a: int, b: int) -> tuple[float, int | None]:
    """(cost, intermediate lane or None) of going from lane a to lane b."""
    if a == b:
        return 0.0, None
    la = m.lanes[a]
    if b in la.successors:
        return _COST_SUCCESSOR, None
    if b in (la.adjacent_left, la.adjacent_right):
        return _COST_ADJACENT, None
    for s in la.successors:
        if b in m.lanes[s].successors:
            return _COST_TWO_HOP, s
    return _COST_JUMP, None


def _viterbi(m: Map, points: list[tuple[np.ndarray, np.ndarray]]) -> list[int]:
    """Most plausible lane sequence through per-point candidates (ids [C], heading error [C]).

    Cost = heading error + transition cost (same lane 0, successor, adjacent lane, successor
    of a successor (its middle lane is inserted), anything else); sequential over points.
    """
    if not points:
        return []
    cost = points[0][1].astype(float)
    back: list[np.ndarray] = []
    for (prev_ids, _), (cur_ids, cur_err) in zip(points[:-1], points[1:]):
        trans = np.array([[_transition(m, int(a), int(b))[0] for b in cur_ids] for a in prev_ids])
        total = cost[:, None] + trans  # [C_prev, C_cur]
        back.append(np.argmin(total, axis=0))
        cost = total.min(axis=0) + cur_err
    k = int(np.argmin(cost))
    path = [k]
    for b in reversed(back):
        k = int(b[k])
        path.append(k)
    lanes = [int(points[i][0][j]) for i, j in enumerate(reversed(path))]
    seq: list[int] = []
    for lane in lanes:
        if seq and seq[-1] == lane:
            continue
        if seq:
            mid = _transition(m, seq[-1], lane)[1]
            if mid is not None:
                seq.append(mid)
        seq.append(lane)
    return seq


def extend_ahead(m: Map, route: list[int], ahead_m: float) -> list[int]:
    """Append successors (the straightest one at forks) until ``ahead_m`` more metres."""
    if not route:
        return route
    out = list(route)
    seen = set(out)
    gained = 0.0
    while gained < ahead_m:
        last = m.lanes[out[-1]]
        succ = [s for s in last.successors if s not in seen and s in m.lanes]
        if not succ:
            break
        d_end = last.centerline[-1] - last.centerline[-2]
        h_end = np.arctan2(d_end[1], d_end[0])

        def turn(s):
            c = m.lanes[s].centerline
            d = c[min(len(c) - 1, 2)] - c[0]
            return abs(wrap_angle(np.arctan2(d[1], d[0]) - h_end))

        nxt = min(succ, key=turn)
        out.append(nxt)
        seen.add(nxt)
        gained += m.lanes[nxt].length_m
    return out


def match_route(m: Map, states: np.ndarray, valid: np.ndarray, ahead_m: float = 200.0) -> tuple[int, ...]:
    """Map-matched lanes of the recorded path, extended ``ahead_m`` along successors."""
    return tuple(extend_ahead(m, match_lanes(m, states, valid), ahead_m))

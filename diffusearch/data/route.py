"""Map matching of a recorded path to a lane sequence (the scene's route)."""

from __future__ import annotations

import numpy as np

from diffusearch.dynamics import wrap_angle
from diffusearch.types import Map

_SUBSAMPLE = 5  # match every 5th state (0.5 s)


def _index(m: Map):
    """Cached (STRtree of lane polygons, lane ids [L], centre lines as shapely LineStrings [L])."""
    import shapely

    if "data_route_index" not in m._cache:
        ids = list(m.lanes)
        polys = [m.lane_polygons()[i] for i in ids]
        lines = [shapely.LineString(m.lanes[i].centerline) for i in ids]
        m._cache["data_route_index"] = (shapely.STRtree(polys), np.array(ids), np.asarray(lines))
    return m._cache["data_route_index"]


def match_lanes(m: Map, states: np.ndarray, valid: np.ndarray) -> list[int]:
    """Lanes a path drives through, in order (consecutive duplicates removed).

    Args:
        states: [T, 4] centre states; valid: [T] bool.
    Each matched point (every 0.5 s) takes, among the lanes containing it whose centre-line
    direction is within 90 deg of the heading, the previous point's lane if still possible,
    else the best-aligned one.
    """
    import shapely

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
    seq: list[int] = []
    for k in np.unique(pi):  # sequential: each choice depends on the previous one
        sel = pi == k
        cands = ids[li[sel]]
        if seq and seq[-1] in cands:
            continue
        seq.append(int(cands[np.argmin(err[sel])]))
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

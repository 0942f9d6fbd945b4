"""Map matching of a recorded path to a lane sequence (the scene's route)."""

from __future__ import annotations

import numpy as np

from diffusearch.dynamics import wrap_angle
from diffusearch.types import Map

_SUBSAMPLE = 5  # match every 5th state (0.5 s)


def _tree(m: Map):
    import shapely

    if "data_route_tree" not in m._cache:
        ids = list(m.lanes)
        polys = [m.lane_polygons()[i] for i in ids]
        m._cache["data_route_tree"] = (shapely.STRtree(polys), np.array(ids))
    return m._cache["data_route_tree"]


def _lane_heading(m: Map, lane_id: int, xy: np.ndarray) -> float:
    """Direction [rad] of the lane's centre line segment nearest to ``xy``."""
    c = m.lanes[lane_id].centerline
    seg = np.diff(c, axis=0)
    rel = xy - c[:-1]
    L2 = np.maximum((seg**2).sum(1), 1e-9)
    u = np.clip((rel * seg).sum(1) / L2, 0, 1)
    d = ((c[:-1] + u[:, None] * seg - xy) ** 2).sum(1)
    k = int(np.argmin(d))
    return float(np.arctan2(seg[k, 1], seg[k, 0]))


def match_lanes(m: Map, states: np.ndarray, valid: np.ndarray) -> list[int]:
    """Lanes a path drives through, in order (consecutive duplicates removed).

    Args:
        states: [T, 4] centre states; valid: [T] bool.
    Each matched point takes, among the lanes containing it whose direction is within 90 deg
    of the heading, the previous point's lane if still possible, else the best-aligned one.
    """
    import shapely

    idx = np.nonzero(valid)[0][::_SUBSAMPLE]
    if idx.size == 0 or not m.lanes:
        return []
    tree, ids = _tree(m)
    pts = shapely.points(states[idx, 0], states[idx, 1])
    pi, li = tree.query(pts, predicate="intersects")
    seq: list[int] = []
    for k in range(idx.size):
        cands = ids[li[pi == k]]
        if cands.size == 0:
            continue
        xy, head = states[idx[k], :2], states[idx[k], 2]
        errs = np.array([abs(wrap_angle(_lane_heading(m, int(c), xy) - head)) for c in cands])
        ok = errs < np.pi / 2
        if not ok.any():
            continue
        if seq and seq[-1] in cands[ok]:
            continue
        seq.append(int(cands[ok][np.argmin(errs[ok])]))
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

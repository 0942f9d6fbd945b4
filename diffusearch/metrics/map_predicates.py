"""Map predicates of the nuPlan metrics on a lanelet map (spec NUPLAN_METRICS.md section 2.0).

Lanelet mapping used throughout :mod:`diffusearch.metrics`:
    lane            = a :class:`~diffusearch.types.Lane` with ``in_intersection=False``
    lane connector  = a :class:`~diffusearch.types.Lane` with ``in_intersection=True``
    roadblock       = a lane plus its adjacent same-direction lanes (transitive closure of
                      ``adjacent_left`` / ``adjacent_right``)
    intersection    = the union of the lane-connector polygons
    drivable area   = ``Map.drivable_area``; for drivable-area compliance also the road continued
                      past the lanes the recording's window cuts off (``drivable_open``)

Route objects are returned as arrays of *lane indices* into :class:`LaneIndex` (``index.ids[i]``
is the lane id), kept in the order nuPlan would produce them. Membership of many points in many
lanes is computed at once with one numpy bounding-box filter plus shapely's vectorised ``intersects_xy``; only the genuinely sequential continuity
rules of ``get_route`` loop over time.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse as sp
import shapely

from diffusearch import map_index
from diffusearch.geometry import box_corners
from diffusearch.types import Map

_EMPTY = np.zeros(0, np.int64)
PROXIMAL_CONNECTOR_M = 5.0  # [m] a pose this close to the previous connector keeps it (get_route)


@dataclass(frozen=True)
class LaneIndex:
    """Array view of a map's lane graph, built once per map (see :func:`lane_index`).

    Attributes:
        ids: [L] int64 lane ids.
        pos: {lane id: row}.
        polygons, centerlines: [L] shapely Polygons / LineStrings.
        is_connector: [L] bool, lanes inside an intersection.
        speed_limit: [L] float [m/s], NaN where unknown.
        succ: [L, L] sparse bool, ``succ[i, j]`` = lane j is a successor of lane i.
        roadblock: [L] int, roadblock index of each lane.
        roadblock_polygons: [R] shapely polygons (union of the roadblock's lanes).
        bounds: [L, 4] (xmin, ymin, xmax, ymax) of each polygon.
        drivable: the (prepared) drivable-area geometry.
        drivable_open: ``drivable`` with every lane cut off by the map's edge continued straight
            (:func:`~diffusearch.map_index.planning_area`; prepared).
    """

    ids: np.ndarray
    pos: dict
    polygons: np.ndarray
    centerlines: np.ndarray
    is_connector: np.ndarray
    speed_limit: np.ndarray
    succ: Any
    roadblock: np.ndarray
    roadblock_polygons: np.ndarray
    bounds: np.ndarray
    drivable: Any
    drivable_open: Any

    def drivable_area(self, open_ends: bool = False) -> Any:
        """``drivable``, or with ``open_ends`` ``drivable_open``."""
        return self.drivable_open if open_ends else self.drivable

    @property
    def num_lanes(self) -> int:
        return int(self.ids.shape[0])

    def successors(self, i: int) -> np.ndarray:
        """Successor rows of lane row ``i``."""
        return self.succ.indices[self.succ.indptr[i]:self.succ.indptr[i + 1]]


def _roadblocks(m: Map, ids: np.ndarray, pos: dict) -> np.ndarray:
    """Union-find over same-direction adjacency -> [L] roadblock index (0..R-1)."""
    parent = np.arange(len(ids))

    def find(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for i, lid in enumerate(ids):
        ln = m.lanes[int(lid)]
        for nb in (ln.adjacent_left, ln.adjacent_right):
            if nb is not None and nb in pos:
                a, b = find(i), find(pos[nb])
                parent[max(a, b)] = min(a, b)
    roots = np.array([find(i) for i in range(len(ids))], np.int64)
    return np.unique(roots, return_inverse=True)[1].astype(np.int64)


def lane_index(m: Map) -> LaneIndex:
    """The :class:`LaneIndex` of ``m`` (cached in ``map_index.derived(m)``)."""
    key = "metrics_lane_index"
    cache = map_index.derived(m)
    if key in cache:
        return cache[key]
    if not m.lanes:
        raise ValueError(f"Map({m.name}).lanes: empty, the nuPlan metrics need a lane graph")
    ids = np.array(sorted(m.lanes), np.int64)
    pos = {int(i): k for k, i in enumerate(ids)}
    polys_d = map_index.lane_polygons(m)
    polygons = np.array([polys_d[int(i)] for i in ids], dtype=object)
    centerlines = np.array([shapely.LineString(np.asarray(m.lanes[int(i)].centerline, np.float64))
                            for i in ids], dtype=object)
    lanes = [m.lanes[int(i)] for i in ids]
    is_conn = np.array([ln.in_intersection for ln in lanes], bool)
    limit = np.array([np.nan if not ln.speed_limit_mps else float(ln.speed_limit_mps)
                      for ln in lanes])
    rows, cols = [], []
    for k, ln in enumerate(lanes):
        for s in ln.successors:
            if s in pos:
                rows.append(k)
                cols.append(pos[s])
        for p in ln.predecessors:  # links may be stored on one side only
            if p in pos:
                rows.append(pos[p])
                cols.append(k)
    n = len(ids)
    succ = sp.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, n))
    succ.data[:] = 1.0
    succ.sum_duplicates()
    succ.data[:] = 1.0
    rb = _roadblocks(m, ids, pos)
    rb_polys = np.array([shapely.union_all(polygons[rb == r]) for r in range(rb.max() + 1)],
                        dtype=object)
    drivable = m.drivable_area
    if drivable is None:
        drivable = shapely.union_all(polygons)
    drivable_open = map_index.planning_area(m) if m.drivable_area is not None else drivable
    shapely.prepare(drivable)
    shapely.prepare(drivable_open)
    shapely.prepare(polygons)
    idx = LaneIndex(ids=ids, pos=pos, polygons=polygons, centerlines=centerlines,
                    is_connector=is_conn, speed_limit=limit, succ=succ, roadblock=rb,
                    roadblock_polygons=rb_polys, bounds=shapely.bounds(polygons), drivable=drivable,
                    drivable_open=drivable_open)
    cache[key] = idx
    return idx


# ----------------------------------------------------------------------------- membership
def points_in_polygons(polygons: np.ndarray, bounds: np.ndarray, xy: np.ndarray,
                       chunk: int = 20_000_000) -> tuple[np.ndarray, np.ndarray]:
    """(point, polygon) pairs with the point inside or on the polygon.

    A numpy bounding-box filter over all (point, polygon) pairs, then shapely's vectorised
    ``intersects_xy`` on the survivors (no per-point geometry objects are built).

    Args:
        polygons: [L] (prepared) shapely polygons. bounds: [L, 4] their bounds.
        xy: [P, 2] points [m].
    Returns:
        (pi, li): int arrays of equal length.
    """
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    step = max(1, chunk // max(len(polygons), 1))
    out_p, out_l = [], []
    for lo in range(0, xy.shape[0], step):  # memory chunks only, one in practice
        x, y = xy[lo:lo + step, 0:1], xy[lo:lo + step, 1:2]
        cand = (x >= bounds[:, 0]) & (x <= bounds[:, 2]) & (y >= bounds[:, 1]) & (y <= bounds[:, 3])
        pi, li = np.nonzero(cand)
        ok = shapely.intersects_xy(polygons[li], x[pi, 0], y[pi, 0])
        out_p.append(pi[ok] + lo)
        out_l.append(li[ok])
    if not out_p:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    return np.concatenate(out_p), np.concatenate(out_l)


def membership_pairs(index: LaneIndex, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(point, lane row) pairs for points ``[..., 2]`` (flattened), see :func:`points_in_polygons`."""
    return points_in_polygons(index.polygons, index.bounds, xy)


def membership(index: LaneIndex, xy: np.ndarray) -> np.ndarray:
    """Which lanes contain which points (boundary included).

    Args:
        xy: [..., 2] points, map frame [m].
    Returns:
        [..., L] bool.
    """
    xy = np.asarray(xy, np.float64)
    flat = xy.reshape(-1, 2)
    out = np.zeros((flat.shape[0], index.num_lanes), bool)
    if flat.shape[0]:
        pi, li = membership_pairs(index, flat)
        out[pi, li] = True
    return out.reshape(xy.shape[:-1] + (index.num_lanes,))


def current_route_objects(index: LaneIndex, member: np.ndarray, xy: np.ndarray) -> list[np.ndarray]:
    """nuPlan ``get_current_route_objects`` for many points at once.

    The (non-connector) lane containing the point; where several do (a point on a shared
    boundary) the one whose centerline is nearest. Otherwise every connector containing it.

    Args:
        member: [P, L] from :func:`membership`.
        xy: [P, 2] the points.
    Returns:
        P arrays of lane rows.
    """
    lanes = member & ~index.is_connector
    nlanes = lanes.sum(-1)
    best = np.argmax(lanes, axis=-1)
    multi = np.flatnonzero(nlanes > 1)
    if multi.size:  # rare: tie-break by centerline distance (vectorised over the pairs)
        pi, li = np.nonzero(lanes[multi])
        d = shapely.distance(index.centerlines[li], shapely.points(xy[multi[pi]]))
        dm = np.full((multi.size, index.num_lanes), np.inf)
        dm[pi, li] = d
        best[multi] = np.argmin(dm, axis=-1)
    conns = member & index.is_connector
    return [np.array([best[p]], np.int64) if nlanes[p] else np.flatnonzero(conns[p])
            for p in range(member.shape[0])]


def route_objs(m: Map, xy: np.ndarray) -> list[int]:
    """Lane ids of the route objects at point ``xy`` [2] (spec 2.0 ``route_objs``)."""
    index = lane_index(m)
    p = np.asarray(xy, np.float64).reshape(1, 2)
    return [int(index.ids[i]) for i in current_route_objects(index, membership(index, p), p)[0]]


def _with_candidates(index: LaneIndex, member_p: np.ndarray, cands: np.ndarray) -> np.ndarray:
    """``get_route_obj_with_candidates``: candidates containing the point, else (with exactly
    one candidate) its successors containing it."""
    found = cands[member_p[cands]]
    if found.size == 0 and cands.size == 1:
        nxt = index.successors(int(cands[0]))
        found = nxt[member_p[nxt]]
    return found


def _remove_extra_connectors(index: LaneIndex, route: list[np.ndarray]) -> list[np.ndarray]:
    """nuPlan ``remove_extra_lane_connectors``: cull multi-connector entries backwards in time.

    Reproduced with its quirk: an entry followed by an empty one (a pose on no lane) becomes empty.
    """
    rev = route[::-1]
    for k in range(1, len(rev)):
        cur = rev[k]
        if cur.size <= 1:
            continue
        nxt = rev[k - 1]
        if cur.size > nxt.size and np.isin(nxt, cur).all():
            rev[k] = nxt
        if cur.size <= 1:
            continue
        if nxt.size and not index.is_connector[nxt[0]]:
            incoming = np.flatnonzero(np.asarray(index.succ[:, int(nxt[0])].todense()).ravel())
            keep = cur[np.isin(cur, incoming)]  # nuPlan filters the original entry
            if keep.size:
                rev[k] = keep
    return rev[::-1]


def driven_route(index: LaneIndex, xy: np.ndarray) -> list[np.ndarray]:
    """nuPlan ``get_route``: route objects of a pose sequence with continuity.

    Args:
        xy: [T, 2] centre positions [m].
    Returns:
        T arrays of lane rows (empty where the pose is on no lane).
    """
    xy = np.asarray(xy, np.float64)
    member = membership(index, xy)
    fresh = current_route_objects(index, member, xy)
    in_inter = (member & index.is_connector).any(-1)
    route: list[np.ndarray] = []
    cur = _EMPTY
    for t in range(xy.shape[0]):  # sequential by definition (continuity)
        if cur.size:
            cur = _with_candidates(index, member[t], cur)
        if cur.size == 0:
            cur = fresh[t]
            prev = route[-1] if route else _EMPTY
            if (t > 1 and prev.size and index.is_connector[prev[0]]
                    and ((cur.size and index.is_connector[cur[0]]) or (not cur.size and in_inter[t]))):
                d = shapely.distance(index.polygons[prev], shapely.Point(*xy[t]))
                near = prev[d < PROXIMAL_CONNECTOR_M]
                if near.size:
                    cur = near
        route.append(cur)
    return _remove_extra_connectors(index, route)


def corners_route(index: LaneIndex, corners: np.ndarray) -> np.ndarray:
    """nuPlan ``extract_corners_route``: route objects of each box corner, with the previous
    step's corner objects as candidates.

    Args:
        corners: [T, 4, 2] ego corners (FL, RL, RR, FR) [m].
    Returns:
        [T, 4, L] bool membership of each corner in its route objects.
    """
    corners = np.asarray(corners, np.float64)
    t_n = corners.shape[0]
    flat = corners.reshape(-1, 2)
    member = membership(index, flat)
    fresh = current_route_objects(index, member, flat)
    member = member.reshape(t_n, 4, -1)
    out = np.zeros_like(member)
    cands = _EMPTY
    for t in range(t_n):  # sequential: candidates come from the previous step
        nxt = _EMPTY
        for c in range(4):
            obj = _with_candidates(index, member[t, c], cands) if cands.size else _EMPTY
            if obj.size == 0:
                obj = fresh[4 * t + c]
                if t == 1:  # nuPlan quirk: the candidate set grows only at the second pose
                    cands = np.union1d(cands, obj)
            nxt = np.union1d(nxt, obj)
            out[t, c, obj] = True
        cands = nxt.astype(np.int64)
    return out


def in_lane(index: LaneIndex, corner_route: np.ndarray) -> np.ndarray:
    """``timestamps_in_common_or_connected_route_objs`` as a mask.

    True where one route object holds all four corners, or (nuPlan
    ``get_connecting_route_object``) the rear corners share an object or one lies in a successor
    of the other's, and some object X is, for each front corner, its object or a predecessor of
    it, and, for each rear corner, its object or a successor of it.

    Args:
        corner_route: [T, 4, L] from :func:`corners_route`.
    Returns:
        [T] bool; False also where any corner is on no lane ("non-drivable").
    """
    r = np.asarray(corner_route, bool)
    any_empty = (~r.any(-1)).any(-1)  # [T] some corner on no lane
    common = r.all(1).any(-1)
    s = index.succ

    def out_ext(m):  # m [T, L] -> m | successors of m
        return m | (np.asarray((sp.csr_matrix(m.astype(np.float64)) @ s).todense()) > 0)

    def in_ext(m):  # m | predecessors of m
        return m | (np.asarray((sp.csr_matrix(m.astype(np.float64)) @ s.T).todense()) > 0)

    fl, rl, rr, fr = r[:, 0], r[:, 1], r[:, 2], r[:, 3]
    rr_x, rl_x = out_ext(rr), out_ext(rl)
    rear_ok = (rl & rr_x).any(-1) | (rr & rl_x).any(-1)
    conn = (in_ext(fl) & rr_x & in_ext(fr) & rl_x).any(-1)
    return ~any_empty & (common | (rear_ok & conn))


def in_intersection(index: LaneIndex, xy: np.ndarray) -> np.ndarray:
    """[..., 2] points -> [...] bool, inside some lane connector (the intersection layer)."""
    return (membership(index, xy) & index.is_connector).any(-1)


def in_drivable_area(index: LaneIndex, xy: np.ndarray, open_ends: bool = False) -> np.ndarray:
    """[..., 2] points -> [...] bool, inside (or on) ``Map.drivable_area`` (``open_ends``: or
    on the road continued past the map's cut-off lane ends)."""
    xy = np.asarray(xy, np.float64)
    return shapely.intersects_xy(index.drivable_area(open_ends), xy[..., 0], xy[..., 1])


def ego_in_lane(m: Map, boxes: np.ndarray) -> np.ndarray:
    """Convenience: :func:`in_lane` of a box sequence ``[T, 5]`` (centre boxes) -> ``[T]`` bool."""
    index = lane_index(m)
    return in_lane(index, corners_route(index, box_corners(np.asarray(boxes, np.float64))))

"""Derived data of a :class:`~diffusearch.types.Map`: ESDF grids and tiles, lane polygons,
the lane STRtree and point-in-lane queries.

This module owns every cache computed from a map. :func:`derived` holds one dict per live
``Map`` object (keyed by identity, dropped when the map is garbage-collected), so the frozen
data model stays pure data and a copied or unpickled map starts with an empty cache.
Keys are namespaced by their user (``"esdf"``, ``"features.lanes"``, ``"cr_network"``, ...).
"""

from __future__ import annotations

import weakref
from typing import Any

import numpy as np
import shapely

from diffusearch.geometry import esdf_grid, signed_distance_grid
from diffusearch.types import DirectionGrid, EsdfGrid, Map

_DERIVED: dict[int, dict] = {}


def derived(m: Map) -> dict:
    """The cache of data derived from ``m``; lives as long as the map object."""
    d = _DERIVED.get(id(m))
    if d is None:
        d = _DERIVED[id(m)] = {}
        weakref.finalize(m, _DERIVED.pop, id(m), None)
    return d


def esdf(m: Map, center_xy: np.ndarray, size_m: float = 120.0,
         resolution_m: float = 0.25, open_ends: bool = True) -> EsdfGrid:
    """Signed-distance grid of the drivable area on a square of side ``size_m`` around
    ``center_xy`` (cached per snapped centre, size, resolution and ``open_ends``).

    ``open_ends``: the area is :func:`planning_area` (the road continues straight past the
    lane ends where the map is cut off); False: ``m.drivable_area`` as it is.
    """
    cache = derived(m)
    c = np.round(np.asarray(center_xy, dtype=np.float64) / (size_m / 4)) * (size_m / 4)
    key = ("esdf", float(c[0]), float(c[1]), float(size_m), float(resolution_m), open_ends)
    if key not in cache:
        grid = _esdf_from_tiles(m, c, float(size_m), float(resolution_m), open_ends)
        cache[key] = (grid if grid is not None
                      else esdf_grid(_area(m, open_ends), c, size_m, resolution_m))
    return cache[key]


MAP_END_PROBE_M = 30.0  # how far past a lane's end another lane is looked for
MAP_END_PROBE_SIDE_M = 5.0  # ... and how far beside it (beyond the lane's own half width)
MAP_END_EXTENSION_M = 400.0  # how far the road is continued past a cut-off end (> 8 s at 45 m/s)


def cut_lane_ends(m: Map) -> list[int]:
    """Ids of the lanes that end where the map is cut off (cached).

    A recording's map is a window of the road: its lanes stop at the window's edge although the
    road goes on. A lane without successors ends at the map's edge when no other lane lies in
    the probe box past its end (:data:`MAP_END_PROBE_M` ahead, the lane's width plus
    :data:`MAP_END_PROBE_SIDE_M` to each side); an acceleration lane that tapers beside a lane
    going on, or a lane that ends at a junction, is not cut off.
    """
    cache = derived(m)
    if "cut_ends" not in cache:
        tree, ids = lane_tree(m)
        out = []
        for i, ln in m.lanes.items():
            if ln.successors:
                continue
            probe = _end_box(ln, MAP_END_PROBE_M, MAP_END_PROBE_SIDE_M, start_m=1.0)
            hits = [ids[int(k)] for k in tree.query(probe, predicate="intersects")]
            if all(j == i for j in hits):
                out.append(i)
        cache["cut_ends"] = out
    return cache["cut_ends"]


def planning_area(m: Map):
    """``m.drivable_area`` with every :func:`cut_lane_ends` lane continued straight for
    :data:`MAP_END_EXTENSION_M` (cached): the area the objectives' ESDF is built from, so that an
    8 s motorway plan is not off-road for running past the end of the recorded map."""
    cache = derived(m)
    if "planning_area" not in cache:
        ext = [_end_box(m.lanes[i], MAP_END_EXTENSION_M, 0.0) for i in cut_lane_ends(m)]
        cache["planning_area"] = (shapely.union_all([m.drivable_area, *ext]) if ext
                                  else m.drivable_area)
    return cache["planning_area"]


def _area(m: Map, open_ends: bool):
    return planning_area(m) if open_ends else m.drivable_area


def _end_box(ln, length_m: float, side_m: float, start_m: float = 0.0):
    """Polygon continuing lane ``ln`` past its end: its last cross-section (widened by
    ``side_m`` each side), from ``start_m`` to ``length_m`` along its final direction."""
    c = np.asarray(ln.centerline, np.float64)
    seg = c[-1] - c[max(0, len(c) - 4)]  # the last few points: a steadier direction
    d = seg / max(float(np.hypot(*seg)), 1e-9)
    n = np.array([-d[1], d[0]])
    left, right = np.asarray(ln.left[-1], np.float64), np.asarray(ln.right[-1], np.float64)
    left = left + side_m * n
    right = right - side_m * n
    return shapely.Polygon([left + start_m * d, right + start_m * d,
                            right + length_m * d, left + length_m * d])


def _esdf_from_tiles(m: Map, c: np.ndarray, size_m: float, resolution_m: float,
                     open_ends: bool = True):
    """The snapped grid around ``c`` assembled from 4 x 4 cached tiles of side ``size/4``
    (a moving ego's next grid shares 12 of them), or None when ``size/4`` is not a whole
    number of cells. Tiles are exact grids of their own (``geometry.signed_distance_grid``)
    sharing border rows, so the result equals ``esdf_grid`` at ``c``."""
    cache = derived(m)
    step = size_m / 4
    k = int(round(step / resolution_m))
    if k < 1 or abs(k * resolution_m - step) > 1e-9 * step or \
            int(np.ceil(size_m / resolution_m)) != 4 * k:
        return None
    n = 4 * k + 1
    t0 = np.round(c / step).astype(np.int64) - 2  # tile index of the grid's origin (x, y)
    values = np.empty((n, n), np.float32)
    for a in range(4):  # rows (y)
        for b in range(4):  # columns (x)
            ix, iy = int(t0[0]) + b, int(t0[1]) + a
            key = ("esdf_tile", ix, iy, step, resolution_m, open_ends)
            if key not in cache:
                cache[key] = signed_distance_grid(
                    _area(m, open_ends), np.array([ix * step, iy * step]), (k + 1, k + 1),
                    resolution_m)
            values[a * k:(a + 1) * k + 1, b * k:(b + 1) * k + 1] = cache[key]
    origin = c - 0.5 * (n - 1) * resolution_m
    return EsdfGrid(origin_xy=origin, resolution_m=resolution_m, values=values)


LANE_DIRECTION_RESOLUTION_M = 0.5
LANE_DIRECTION_AGREEMENT = 0.7  # |mean of the covering lanes' unit directions| kept from here
NO_LANE_DIRECTION = DirectionGrid(origin_xy=np.zeros(2), resolution_m=1.0,
                                  values=np.zeros((2, 2, 2), np.float32))  # a map without lanes


def lane_direction(m: Map, resolution_m: float = LANE_DIRECTION_RESOLUTION_M) -> DirectionGrid:
    """The lanes' driving direction over the whole map (cached): at each grid point inside a
    lane, the unit direction of its centre line's nearest segment, averaged over the covering
    lanes; zero off the lanes and where that mean is shorter than
    :data:`LANE_DIRECTION_AGREEMENT` (lanes of crossing or opposite directions)."""
    cache = derived(m)
    key = ("lane_direction", float(resolution_m))
    if key in cache:
        return cache[key]
    polys = lane_polygons(m)
    ids = [i for i in polys if not polys[i].is_empty]
    if not ids:
        cache[key] = NO_LANE_DIRECTION
        return NO_LANE_DIRECTION
    bounds = shapely.bounds(np.array([polys[i] for i in ids], dtype=object))  # [L, 4]
    origin = np.floor(bounds[:, :2].min(0) / resolution_m) * resolution_m - resolution_m
    shape = (np.ceil((bounds[:, 2:].max(0) - origin) / resolution_m).astype(np.int64) + 2)[::-1]
    acc = np.zeros((*shape, 2), np.float64)
    count = np.zeros(tuple(shape), np.int64)
    for lane_id in ids:
        poly = polys[lane_id]
        j0, i0 = np.floor((np.asarray(poly.bounds[:2]) - origin) / resolution_m).astype(np.int64)
        j1, i1 = np.ceil((np.asarray(poly.bounds[2:]) - origin) / resolution_m).astype(np.int64)
        ii, jj = np.mgrid[i0:i1 + 1, j0:j1 + 1]
        x, y = origin[0] + jj * resolution_m, origin[1] + ii * resolution_m
        shapely.prepare(poly)
        inside = shapely.intersects_xy(poly, x, y)
        if not inside.any():
            continue
        acc[ii[inside], jj[inside]] += _segment_directions(
            np.asarray(m.lanes[lane_id].centerline, np.float64),
            np.stack([x[inside], y[inside]], -1))
        count[ii[inside], jj[inside]] += 1
    mean = acc / np.maximum(count, 1)[..., None]
    coherent = np.hypot(mean[..., 0], mean[..., 1]) >= LANE_DIRECTION_AGREEMENT
    grid = DirectionGrid(origin_xy=origin, resolution_m=float(resolution_m),
                         values=np.where(coherent[..., None], mean, 0.0).astype(np.float32))
    cache[key] = grid
    return grid


def _segment_directions(line: np.ndarray, pts: np.ndarray, chunk: int = 4096) -> np.ndarray:
    """Unit direction ``[N, 2]`` of the segment of ``line [P, 2]`` nearest to each point."""
    start, seg = line[:-1], np.diff(line, axis=0)
    length2 = np.maximum((seg * seg).sum(-1), 1e-12)
    unit = seg / np.sqrt(length2)[:, None]
    out = np.empty((len(pts), 2))
    for a in range(0, len(pts), chunk):
        r = pts[a:a + chunk, None, :] - start  # [n, S, 2]
        t = np.clip((r * seg).sum(-1) / length2, 0.0, 1.0)
        d2 = ((r - t[..., None] * seg) ** 2).sum(-1)
        out[a:a + chunk] = unit[np.argmin(d2, -1)]
    return out


def lane_polygons(m: Map) -> dict[int, Any]:
    """Cached {lane id: shapely Polygon}."""
    cache = derived(m)
    if "polys" not in cache:
        cache["polys"] = {i: ln.polygon() for i, ln in m.lanes.items()}
    return cache["polys"]


def lane_tree(m: Map):
    """Cached (shapely STRtree of the lane polygons, lane id of each tree item)."""
    cache = derived(m)
    if "tree" not in cache:
        polys = lane_polygons(m)
        ids = list(polys)
        cache["tree"] = (shapely.STRtree([polys[i] for i in ids]), ids)
    return cache["tree"]


def lanes_at(m: Map, xy: np.ndarray) -> list[int]:
    """Ids of the lanes whose polygon contains the point ``xy`` [2]."""
    tree, ids = lane_tree(m)
    hits = tree.query(shapely.Point(float(xy[0]), float(xy[1])), predicate="intersects")
    return [ids[int(k)] for k in hits]


def nearest_lane(m: Map, xy: np.ndarray) -> int:
    """Id of the lane whose polygon is nearest to the point ``xy`` [2]."""
    tree, ids = lane_tree(m)
    return ids[int(tree.query_nearest(shapely.Point(float(xy[0]), float(xy[1])))[0])]

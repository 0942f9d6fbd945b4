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
         resolution_m: float = 0.25) -> EsdfGrid:
    """Signed-distance grid of ``m.drivable_area`` on a square of side ``size_m`` around
    ``center_xy`` (cached per snapped centre, size and resolution)."""
    cache = derived(m)
    c = np.round(np.asarray(center_xy, dtype=np.float64) / (size_m / 4)) * (size_m / 4)
    key = ("esdf", float(c[0]), float(c[1]), float(size_m), float(resolution_m))
    if key not in cache:
        grid = _esdf_from_tiles(m, c, float(size_m), float(resolution_m))
        cache[key] = (grid if grid is not None
                      else esdf_grid(m.drivable_area, c, size_m, resolution_m))
    return cache[key]


def _esdf_from_tiles(m: Map, c: np.ndarray, size_m: float, resolution_m: float):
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
            key = ("esdf_tile", ix, iy, step, resolution_m)
            if key not in cache:
                cache[key] = signed_distance_grid(
                    m.drivable_area, np.array([ix * step, iy * step]), (k + 1, k + 1),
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

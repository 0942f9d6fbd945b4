"""Conversions from diffusearch types to CommonRoad objects (commonroad-io, pycrcc)."""

from __future__ import annotations

import numpy as np

from diffusearch import map_index
from diffusearch.types import Map


def lanelet_network(road: Map):
    """A CommonRoad ``LaneletNetwork`` with one lanelet per :class:`~diffusearch.types.Lane`
    (cached on the map)."""
    # lazy: commonroad-io takes ~0.7 s to import; only CommonRoad I/O needs it
    from commonroad.scenario.lanelet import Lanelet, LaneletNetwork

    cache = map_index.derived(road)
    if "cr_network" not in cache:
        lanelets = [
            Lanelet(left_vertices=np.asarray(ln.left, float), center_vertices=np.asarray(ln.centerline, float),
                    right_vertices=np.asarray(ln.right, float), lanelet_id=int(ln.id),
                    predecessor=[int(i) for i in ln.predecessors if i in road.lanes],
                    successor=[int(i) for i in ln.successors if i in road.lanes],
                    adjacent_left=ln.adjacent_left if ln.adjacent_left in road.lanes else None,
                    adjacent_left_same_direction=True if ln.adjacent_left in road.lanes else None,
                    adjacent_right=ln.adjacent_right if ln.adjacent_right in road.lanes else None,
                    adjacent_right_same_direction=True if ln.adjacent_right in road.lanes else None)
            for ln in road.lanes.values()]
        cache["cr_network"] = LaneletNetwork.create_from_lanelet_list(lanelets)
    return cache["cr_network"]


def road_scenario(road: Map, dt_s: float = 0.1):
    """A CommonRoad ``Scenario`` holding only the map's lanelet network (cached on the map)."""
    # lazy: commonroad-io takes ~0.7 s to import; only CommonRoad I/O needs it
    from commonroad.scenario.scenario import Scenario

    key = ("cr_scenario", float(dt_s))
    cache = map_index.derived(road)
    if key not in cache:
        sc = Scenario(dt=dt_s)
        sc.add_objects(lanelet_network(road))
        cache[key] = sc
    return cache[key]


def rect(box: np.ndarray):
    """pycrcc ``RectOBB`` of one box ``[5]`` (x, y, heading, length, width)."""
    import commonroad_dc.pycrcc as pycrcc  # lazy: drivability checker, only for CommonRoad checks

    x, y, h, length, width = (float(v) for v in box)
    return pycrcc.RectOBB(0.5 * length, 0.5 * width, h, x, y)


def time_variant(boxes: np.ndarray, valid: np.ndarray | None = None, start_step: int = 0) -> list:
    """pycrcc ``TimeVariantCollisionObject``s of one track ``[T, 5]``, one per contiguous
    valid run (the checker needs gap-free objects)."""
    import commonroad_dc.pycrcc as pycrcc  # lazy: drivability checker, only for CommonRoad checks

    t = boxes.shape[0]
    valid = np.ones(t, bool) if valid is None else np.asarray(valid, bool)
    out = []
    edges = np.flatnonzero(np.diff(np.r_[0, valid.astype(np.int8), 0]))
    for lo, hi in zip(edges[::2], edges[1::2]):
        tvo = pycrcc.TimeVariantCollisionObject(int(start_step + lo))
        for k in range(lo, hi):
            tvo.append_obstacle(rect(boxes[k]))
        out.append(tvo)
    return out

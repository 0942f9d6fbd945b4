"""Save and load a :class:`~diffusearch.types.Rollout` as ``<stem>.npz`` + ``<stem>.json``.

Arrays (ego, actuators, expert, plans, agent tracks, lane polylines, the drivable area as
WKB bytes) go into the npz, read with ``allow_pickle=False``; everything else (names, vehicle,
route, lane graph, info) into the json. No pickle anywhere.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np
import shapely

from diffusearch.types import Lane, Map, Rollout, Tracks, VehicleParams

FORMAT_VERSION = 1
_TRACK_FIELDS = ("ids", "x", "y", "heading", "speed", "vx", "vy", "length", "width",
                 "agent_type", "valid")


def _stem(path) -> Path:
    p = Path(path)
    return p.with_suffix("") if p.suffix in (".npz", ".json") else p


def _jsonable(x):
    """Convert numpy scalars/arrays inside ``x`` to plain JSON types."""
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, float) and not np.isfinite(x):
        return None if np.isnan(x) else (1e308 if x > 0 else -1e308)
    return x


def save_rollout(rollout: Rollout, path) -> Path:
    """Write ``rollout`` to ``<stem>.npz`` and ``<stem>.json``; returns the npz path."""
    stem = _stem(path)
    stem.parent.mkdir(parents=True, exist_ok=True)
    arrays: dict[str, Any] = {"ego": rollout.ego, "ego_accel": rollout.ego_accel,
                              "ego_steer": rollout.ego_steer, "expert": rollout.expert,
                              "expert_valid": rollout.expert_valid}
    if rollout.plans is not None:
        arrays["plans"] = rollout.plans
    for k in _TRACK_FIELDS:
        arrays[f"agents.{k}"] = getattr(rollout.agents, k)
    lanes = list(rollout.map.lanes.values())
    lane_meta = []
    for j, ln in enumerate(lanes):
        for k in ("centerline", "left", "right"):
            arrays[f"lane{j}.{k}"] = ln.centerline if k == "centerline" else getattr(ln, k)
        lane_meta.append({"id": int(ln.id), "successors": list(ln.successors),
                          "predecessors": list(ln.predecessors),
                          "adjacent_left": ln.adjacent_left, "adjacent_right": ln.adjacent_right,
                          "speed_limit_mps": ln.speed_limit_mps,
                          "in_intersection": bool(ln.in_intersection)})
    arrays["map.drivable_area_wkb"] = np.frombuffer(shapely.to_wkb(rollout.map.drivable_area),
                                                    dtype=np.uint8)
    npz = stem.with_suffix(".npz")
    np.savez_compressed(npz, **arrays)
    meta = {"format_version": FORMAT_VERSION, "scene_name": rollout.scene_name,
            "dataset": rollout.dataset, "dt_s": rollout.dt_s, "route": list(rollout.route),
            "vehicle": dataclasses.asdict(rollout.vehicle),
            "agents": {"dt_s": rollout.agents.dt_s, "t0_s": rollout.agents.t0_s},
            "map": {"name": rollout.map.name, "lanes": lane_meta},
            "info": _jsonable(rollout.info)}
    stem.with_suffix(".json").write_text(json.dumps(meta, indent=1))
    return npz


def load_rollout(path) -> Rollout:
    """Read a rollout written by :func:`save_rollout` (``path``: the npz, the json or the stem).

    Raises:
        FileNotFoundError / ValueError naming the file and what is missing.
    """
    stem = _stem(path)
    npz, js = stem.with_suffix(".npz"), stem.with_suffix(".json")
    for f in (npz, js):
        if not f.is_file():
            raise FileNotFoundError(f"rollout file {f} not found")
    meta = json.loads(js.read_text())
    if meta.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"{js}: format_version {meta.get('format_version')!r}, "
                         f"expected {FORMAT_VERSION}")
    with np.load(npz, allow_pickle=False) as z:
        a = {k: z[k] for k in z.files}
    try:
        lanes = {}
        for j, lm in enumerate(meta["map"]["lanes"]):
            lanes[lm["id"]] = Lane(
                id=lm["id"], centerline=a[f"lane{j}.centerline"], left=a[f"lane{j}.left"],
                right=a[f"lane{j}.right"], successors=tuple(lm["successors"]),
                predecessors=tuple(lm["predecessors"]), adjacent_left=lm["adjacent_left"],
                adjacent_right=lm["adjacent_right"], speed_limit_mps=lm["speed_limit_mps"],
                in_intersection=lm["in_intersection"])
        area = shapely.from_wkb(a["map.drivable_area_wkb"].tobytes())
        agents = Tracks(**{k: a[f"agents.{k}"] for k in _TRACK_FIELDS},
                        dt_s=meta["agents"]["dt_s"], t0_s=meta["agents"]["t0_s"])
        return Rollout(
            scene_name=meta["scene_name"], dataset=meta["dataset"],
            map=Map(lanes=lanes, drivable_area=area, name=meta["map"]["name"]),
            vehicle=VehicleParams(**meta["vehicle"]), ego=a["ego"], ego_accel=a["ego_accel"],
            ego_steer=a["ego_steer"], agents=agents, expert=a["expert"],
            expert_valid=a["expert_valid"], route=tuple(meta["route"]), dt_s=meta["dt_s"],
            plans=a.get("plans"), info=meta["info"])
    except KeyError as e:
        raise ValueError(f"rollout {stem}: missing field {e}") from None

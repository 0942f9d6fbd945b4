"""Scenario selection of the benchmark and the reproducible "hard" split.

``benchmark_scenes(split, ...)`` returns the scenes of a split (real:
:func:`diffusearch.data.load_scenes`; ``"synthetic"``: :func:`diffusearch.synthetic.suite`),
keeping those with at least ``min_duration_s`` of logged ego future, at most
``max_per_dataset`` per dataset chosen by a seeded hash of the scene name (independent of
load order).

Hard split (interactive scenes, like the paper's Test14-hard), decided from the log over the
simulated span (``hard_reason``):
* SinD "turn_with_crossing_traffic": the ego's heading changes by > 30 deg, and another
  moving road user's recorded path crosses the ego's (crossing angle > 30 deg) with the two
  passing the crossing point < 5 s apart;
* exiD "merge": the ego ends in a lane not reachable from its start lanes through successor
  links (a lane change: merge or exit), with another vehicle within 30 m of it at some step;
* synthetic: the conflict kinds ("cut_in", "lead_brake", "stopped_vehicle") by scene name.
"""

from __future__ import annotations

import hashlib

import numpy as np
import shapely

from diffusearch import map_index
from diffusearch.data import load_scenes
from diffusearch.sim.simulator import ScenarioTooShort, sim_steps
from diffusearch.synthetic import suite
from diffusearch.types import VEHICLE_TYPES, Scene

DATASETS = ("highD", "SinD", "exiD")
SYNTHETIC_HARD = ("cut_in", "lead_brake", "stopped_vehicle")
TURN_DEG, CROSS_DEG, CROSS_DT_S, MERGE_NEAR_M = 30.0, 30.0, 5.0, 30.0


def _rank(name: str, seed: int) -> str:
    return hashlib.sha1(f"{seed}:{name}".encode()).hexdigest()


def select(scenes: list[Scene], max_per_dataset: int | None, seed: int = 0,
           duration_s: float = 15.0, min_duration_s: float = 8.0) -> tuple[list[Scene], int]:
    """Long-enough scenes, at most ``max_per_dataset`` per dataset (seeded hash order).

    Returns:
        (selected scenes sorted by dataset and name, number skipped as too short).
    """
    ok, short = [], 0
    for s in scenes:
        try:
            sim_steps(s, duration_s, min_duration_s)
            ok.append(s)
        except ScenarioTooShort:
            short += 1
    out = []
    for ds in sorted({s.dataset for s in ok}):
        group = sorted((s for s in ok if s.dataset == ds), key=lambda s: _rank(s.name, seed))
        out += group[:max_per_dataset] if max_per_dataset else group
    return sorted(out, key=lambda s: (s.dataset, s.name)), short


def benchmark_scenes(split: str = "val", datasets=None, data_dir=None,
                     max_per_dataset: int | None = None, seed: int = 0,
                     duration_s: float = 15.0, min_duration_s: float = 8.0) -> tuple[list[Scene], int]:
    """Scenes of ``split``; see :func:`select`.

    Splits: "val", "train", "synthetic", and "val-hard" (the val scenes of the hard split:
    SinD and exiD only, up to ``max_per_dataset`` each, drawn from 25 x as many candidates).
    """
    if split == "synthetic":
        scenes = suite(max_per_dataset or 12, seed=seed)
        return select(scenes, None, seed, duration_s, min_duration_s)
    hard_only = split == "val-hard"
    if split not in ("val", "train", "val-hard"):
        raise ValueError(f"--split {split!r}: expected val, train, val-hard or synthetic")

    datasets = list(datasets or (("SinD", "exiD") if hard_only else DATASETS))
    scenes = []
    for ds in datasets:  # per dataset, so a limit on one does not starve another
        cap = None if not max_per_dataset else (25 if hard_only else 4) * max_per_dataset
        got = load_scenes(split="val" if hard_only else split, datasets=[ds], data_dir=data_dir,
                          max_scenes=cap, future_steps=80, max_future_steps=230, seed=seed)
        scenes += [s for s in got if hard_reason(s, duration_s)] if hard_only else got
    return select(scenes, max_per_dataset, seed, duration_s, min_duration_s)


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def _ego_path(scene: Scene, steps: int) -> np.ndarray:
    c = scene.current
    e = scene.ego.window(c, c + steps)
    return e.states()[0][e.valid[0]]


def _turn(path: np.ndarray) -> bool:
    moving = path[path[:, 3] > 1.0]
    return len(moving) > 1 and abs(_wrap(moving[-1, 2] - moving[0, 2])) > np.deg2rad(TURN_DEG)


def _crossing_traffic(scene: Scene, steps: int) -> bool:
    c, dt = scene.current, scene.dt_s
    e = scene.ego.window(c, c + steps)
    exy = np.stack([e.x[0], e.y[0]], -1)
    if len(exy) < 2:
        return False
    ego_line = shapely.LineString(exy)
    a = scene.agents.window(c, c + steps)
    for k in range(a.num_agents):  # selection only (once per scene), not a hot path
        v = a.valid[k] & (a.speed[k] > 0.5)
        if v.sum() < 2:
            continue
        idx = np.flatnonzero(v)
        axy = np.stack([a.x[k, idx], a.y[k, idx]], -1)
        hit = ego_line.intersection(shapely.LineString(axy))
        if hit.is_empty:
            continue
        p = np.asarray(shapely.get_coordinates(hit))[0]
        ie = int(np.argmin(((exy - p) ** 2).sum(1)))
        ia = int(np.argmin(((axy - p) ** 2).sum(1)))
        ang = abs(_wrap(e.heading[0, ie] - a.heading[k, idx[ia]]))
        cross = np.deg2rad(CROSS_DEG) < ang < np.pi - np.deg2rad(CROSS_DEG)
        if cross and abs(ie - idx[ia]) * dt < CROSS_DT_S:
            return True
    return False


def _lane_change_with_traffic(scene: Scene, steps: int) -> bool:
    path = _ego_path(scene, steps)
    if len(path) < 2:
        return False
    m = scene.map
    start, end = set(map_index.lanes_at(m, path[0, :2])), set(map_index.lanes_at(m, path[-1, :2]))
    if not start or not end:
        return False
    seen, frontier = set(start), set(start)
    for _ in range(30):  # successor closure of the start lanes
        frontier = {s for lid in frontier for s in m.lanes[lid].successors} - seen
        if not frontier:
            break
        seen |= frontier
    if end & seen:
        return False
    c = scene.current
    a = scene.agents.window(c, c + steps)
    e = scene.ego.window(c, c + steps)
    veh = np.isin(a.agent_type, [int(t) for t in VEHICLE_TYPES])[:, None] & a.valid & e.valid
    d = np.hypot(a.x - e.x, a.y - e.y)
    return bool((veh & (d < MERGE_NEAR_M)).any())


def hard_reason(scene: Scene, duration_s: float = 15.0) -> str | None:
    """Why ``scene`` belongs to the hard split (see module docstring), or None."""
    steps = int(round(duration_s / scene.dt_s))
    if scene.dataset == "synthetic":
        return next((k for k in SYNTHETIC_HARD if k in scene.name), None)
    if scene.dataset == "SinD":
        path = _ego_path(scene, steps)
        if _turn(path) and _crossing_traffic(scene, steps):
            return "turn_with_crossing_traffic"
        return None
    if scene.dataset == "exiD":
        return "merge" if _lane_change_with_traffic(scene, steps) else None
    return None

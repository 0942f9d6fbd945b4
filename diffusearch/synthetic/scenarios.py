"""Named synthetic scenarios: procedural maps + IDM traffic + a sensible, collision-free expert.

Time axis: ``HISTORY_STEPS`` (20) history steps, the current step (index 20), then 230 future
steps (room for a 15 s closed loop plus an 8 s horizon), at 10 Hz. The kinds themselves live in
:mod:`diffusearch.synthetic.kinds`; this module assembles a drawn kind into a
:class:`~diffusearch.types.Scene`, checks its promised properties and retries the seeded stream
until they hold.
"""

from __future__ import annotations

import dataclasses
import zlib

import numpy as np

from diffusearch import map_index
from diffusearch.synthetic import checks
from diffusearch.synthetic.kinds import (_BUILDERS, _EGO, _EXPERT_MARGIN_M, _MAX_DRAWS, CURRENT,
                                         CV_COLLIDES, CV_SAFE, DENSITIES, EXPERT_MAX_DECEL,
                                         FUTURE_STEPS, KIND_NOTES, NUM_STEPS, SCENARIO_KINDS,
                                         _Draft)
from diffusearch.types import Scene, Tracks

__all__ = ["SCENARIO_KINDS", "DENSITIES", "KIND_NOTES", "CV_COLLIDES", "CV_SAFE", "CURRENT",
           "FUTURE_STEPS", "NUM_STEPS", "EXPERT_MAX_DECEL", "make_scenario", "suite",
           "scene_problems"]


# ----------------------------------------------------------------------------- assembly
def _route(scene_map, xy: np.ndarray) -> tuple[int, ...]:
    """Lane ids the ego occupies along ``xy`` [T, 2], in order.

    At every 2nd point, of the lanes containing it (preferring those reachable from the
    previous one), the one whose centreline stays closest over the next 2 s (this resolves the
    overlapping connectors of an intersection). A lane change across a segment boundary gets
    the intermediate lane inserted, so consecutive entries are always successor or neighbour.
    """
    lanes = scene_map.lanes

    def linked(a, b):
        la = lanes[a]
        return b == a or b in la.successors or b in (la.adjacent_left, la.adjacent_right)

    route: list[int] = []
    for t in range(0, len(xy), 2):
        ids = map_index.lanes_at(scene_map, xy[t])
        if route:
            ids = [i for i in ids if linked(route[-1], i)] or ids
        if not ids:
            continue
        look = xy[t:t + 21:10]
        cost = [np.mean(np.min(np.hypot(*(lanes[i].centerline[None] - look[:, None]).T), 0))
                for i in ids]
        best = ids[int(np.argmin(cost))]
        if route and not linked(route[-1], best):
            la = lanes[route[-1]]
            via = [j for j in (*la.successors, la.adjacent_left, la.adjacent_right)
                   if j is not None and linked(j, best)]
            route.extend(via[:1])
        if not route or route[-1] != best:
            route.append(best)
    return tuple(route)


def _assemble(kind: str, seed: int, density: str, draft: _Draft) -> Scene:
    res = draft.result
    n = res.x.shape[0]
    ego = res.tracks([0], [0])
    agents = res.tracks(np.arange(1, n), np.arange(1, n))
    if draft.extra is not None and draft.extra.num_agents:
        extra = dataclasses.replace(draft.extra, ids=n + np.arange(draft.extra.num_agents))
        agents = Tracks.concat([agents, extra])
    xy = np.stack([ego.x[0], ego.y[0]], -1)
    name = f"{kind}-{density}-s{seed}" if kind == "dense_lane_change" else f"{kind}-s{seed}"
    route = _route(draft.layout.map, xy[CURRENT:])
    return Scene(map=draft.layout.map, agents=agents, ego=ego, current=CURRENT, route=route,
                 goal_xy=xy[-1].copy(), vehicle=_EGO, name=name, dataset="synthetic")


def scene_problems(kind: str, scene: Scene) -> list[str]:
    """Reasons why ``scene`` lacks the properties its kind promises (empty list: none)."""
    out = []
    if checks.expert_clearance(scene) < _EXPERT_MARGIN_M - 1e-9:
        out.append("expert too close to an agent")
    if checks.agents_clearance(scene) <= 0.0:
        out.append("agents collide with each other")
    if checks.expert_offroad_m(scene, start=0) > 0.05:
        out.append("expert leaves the drivable area")
    if not scene.ego.valid.all():
        out.append("ego leaves its path")
    if (np.diff(scene.ego.speed[0]) / scene.dt_s).min() < -EXPERT_MAX_DECEL[kind] - 0.2:
        out.append("expert brakes too hard")
    if kind in CV_COLLIDES and checks.cv_first_collision(scene) < 0:
        out.append("constant velocity does not collide")
    if kind in CV_COLLIDES and not [d for d in checks.safe_braking_decels(scene) if d >= 2.0]:
        out.append("no constant in-lane braking is collision-free")
    if kind in CV_SAFE and checks.cv_first_collision(scene) >= 0:
        out.append("constant velocity collides")
    return out


def make_scenario(kind: str, seed: int = 0, density: str = "medium") -> Scene:
    """Build the synthetic scene ``kind`` (one of :data:`SCENARIO_KINDS`), deterministic in seed.

    Args:
        kind: scenario kind, see :data:`KIND_NOTES`.
        seed: any int; the same (kind, seed, density) gives identical arrays.
        density: "low" | "medium" | "high" traffic (used by "dense_lane_change").
    Returns:
        A validated :class:`~diffusearch.types.Scene` with ``current = 20`` and 251 steps.
    """
    if kind not in _BUILDERS:
        raise ValueError(f"make_scenario: unknown kind {kind!r}; "
                         f"known: {', '.join(SCENARIO_KINDS)}")
    if density not in DENSITIES:
        raise ValueError(f"make_scenario: density must be one of {DENSITIES}, got {density!r}")
    rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, zlib.crc32(kind.encode()),
                                 DENSITIES.index(density)])
    problems: list[str] = []
    for _ in range(_MAX_DRAWS):
        draft = _BUILDERS[kind](rng, density)
        if draft is None:
            problems = ["no safe expert manoeuvre found"]
            continue
        scene = _assemble(kind, seed, density, draft)
        problems = scene_problems(kind, scene)
        if not problems:
            scene.validate()
            return scene
    raise RuntimeError(f"make_scenario({kind!r}, {seed}): no acceptable draw in {_MAX_DRAWS} "
                       f"tries (last: {'; '.join(problems)})")


def suite(n: int, seed: int = 0) -> list[Scene]:
    """``n`` varied scenes: cycles the kinds (and densities), seeds ``seed, seed + 1, ...``."""
    out = []
    for i in range(n):
        kind = SCENARIO_KINDS[i % len(SCENARIO_KINDS)]
        rnd = i // len(SCENARIO_KINDS)
        density = DENSITIES[(seed + rnd + 1) % 3] if kind == "dense_lane_change" else "medium"
        out.append(make_scenario(kind, seed + rnd, density))
    return out

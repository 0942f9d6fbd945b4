"""Scene -> SceneTensors: ego-centric, fixed-size model inputs and targets (10 Hz).

Frame: the ego frame of the current step (origin at the ego box centre, x along its heading).
All positions/velocities below are in that frame; headings are given as (cos, sin).
Context: the ego's road, i.e. the lanes of the lane-graph components under the ego and the agents
that are not on another component's lanes (:func:`ego_road`); on a one-component map that is all.

Shape legend: A = 1 + MAX_NEIGHBOURS agent slots (slot 0 = ego), H = HISTORY_STEPS + 1 history
steps (last = current), L = MAX_LANES lanes, P = LANE_POINTS points per lane, K = 1 + PRED_NEIGHBOURS
predicted agents (slot k is agent slot k), T1 = HORIZON_STEPS + 1 (index 0 = current, pinned).
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any

import numpy as np
import shapely
import torch

from diffusearch import map_index
from diffusearch.types import HISTORY_STEPS, HORIZON_STEPS, AgentType, Scene

MAX_NEIGHBOURS = 32
PRED_NEIGHBOURS = 10
MAX_LANES = 40
LANE_POINTS = 20
NEIGHBOUR_RADIUS_M = 100.0
LANE_RADIUS_M = 100.0
LANE_BACK_M = 40.0  # lane window behind the ego's nearest point
LANE_AHEAD_M = 160.0  # lane window ahead of it
AGENT_FEATURES = 7  # x, y, cos h, sin h, vx, vy, valid
STATIC_FEATURES = 2 + len(AgentType) + 1  # length, width, type one-hot, is_ego
LANE_FEATURES = 8  # centre xy, left-centre dxy, right-centre dxy, direction cos/sin
LANE_ATTRS = 4  # speed limit / 30 m/s, has limit, on route, in intersection
TARGET_FEATURES = 4  # x, y, cos h, sin h
EGO_ROAD_ONLY = True  # context = the ego's road (see ego_road); False: every lane and agent near


@dataclass(frozen=True, slots=True)
class SceneTensors:
    """Model inputs and (when the scene has a recorded future) targets; numpy, float32.

    Unbatched shapes are given; :func:`collate` stacks a leading batch axis B.

    Attributes:
        agents: [A, H, 7] history (x, y, cos, sin, vx, vy, valid), ego frame, slot 0 = ego.
        agents_static: [A, 11] (length, width [m], type one-hot (7), is_ego).
        agents_mask: [A] bool, slot holds an agent observed at the current step.
        lanes: [L, P, 8] (centre xy, left - centre, right - centre, unit direction), ego frame.
        lanes_attrs: [L, 4] (speed limit / 30, has limit, on route, in intersection).
        lanes_mask: [L] bool.
        target: [K, T1, 4] (x, y, cos, sin), step 0 = current state (the sampler pins it).
        target_mask: [K, T1] bool (False for missing agents or unrecorded steps).
        agent_ids: [A] int64 track ids (-1 for the ego and empty slots).
        origin: [3] float64 (x, y, heading) of the ego frame in the map frame.
        agent_size: [A, 2] (length, width) [m].
        agent_type: [A] int8 AgentType (-1 for empty slots).
    """

    agents: np.ndarray
    agents_static: np.ndarray
    agents_mask: np.ndarray
    lanes: np.ndarray
    lanes_attrs: np.ndarray
    lanes_mask: np.ndarray
    target: np.ndarray
    target_mask: np.ndarray
    agent_ids: np.ndarray
    origin: np.ndarray
    agent_size: np.ndarray
    agent_type: np.ndarray

    def validate(self) -> None:
        """Raise ValueError naming the field whose shape or values are wrong."""
        a, h, l, p, k, t1 = (1 + MAX_NEIGHBOURS, HISTORY_STEPS + 1, MAX_LANES, LANE_POINTS,
                             1 + PRED_NEIGHBOURS, HORIZON_STEPS + 1)
        want = {"agents": (a, h, AGENT_FEATURES), "agents_static": (a, STATIC_FEATURES),
                "agents_mask": (a,), "lanes": (l, p, LANE_FEATURES), "lanes_attrs": (l, LANE_ATTRS),
                "lanes_mask": (l,), "target": (k, t1, TARGET_FEATURES), "target_mask": (k, t1),
                "agent_ids": (a,), "origin": (3,), "agent_size": (a, 2), "agent_type": (a,)}
        for f in fields(self):
            v = getattr(self, f.name)
            if v.shape[-len(want[f.name]):] != want[f.name]:
                raise ValueError(f"SceneTensors.{f.name}: shape {v.shape}, expected [..]{want[f.name]}")
            if v.dtype.kind == "f" and not np.all(np.isfinite(v)):
                raise ValueError(f"SceneTensors.{f.name}: contains NaN or inf")


def _rot(xy: np.ndarray, c: float, s: float) -> np.ndarray:
    """Rotate ``[..., 2]`` by -heading (map -> ego axes), given cos/sin of the heading."""
    return np.stack([c * xy[..., 0] + s * xy[..., 1], -s * xy[..., 0] + c * xy[..., 1]], -1)


def _resample(poly: np.ndarray, n: int) -> np.ndarray:
    """Polyline ``[P, 2]`` -> ``[n, 2]`` equally spaced in arc length."""
    d = np.hypot(*np.diff(poly, axis=0).T)
    s = np.concatenate([[0.0], np.cumsum(d)])
    q = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(q, s, poly[:, 0]), np.interp(q, s, poly[:, 1])], -1)


def _chain(lanes: dict, lid: int, back_m: float, ahead_m: float) -> list[int]:
    """Lane ids of the path through ``lid``: first predecessors back over ``back_m``, first
    successors ahead over ``ahead_m`` past the lane's end (no lane twice)."""
    seq, seen = [lid], {lid}
    got = 0.0
    while got < back_m and lanes[seq[0]].predecessors:
        p = next((q for q in lanes[seq[0]].predecessors if q in lanes), None)
        if p is None or p in seen:
            break
        seq.insert(0, p)
        seen.add(p)
        got += lanes[p].length_m
    got = 0.0
    while got < ahead_m and lanes[seq[-1]].successors:
        n = next((q for q in lanes[seq[-1]].successors if q in lanes), None)
        if n is None or n in seen:
            break
        seq.append(n)
        seen.add(n)
        got += lanes[n].length_m
    return seq


def _pad_rows(rows: list[np.ndarray], width: int, fill: float | None = None) -> np.ndarray:
    """Stack rows of different lengths into ``[R, width, ...]``, padded with ``fill`` (None:
    repeat each row's last value)."""
    if not rows:
        return np.zeros((0, width))
    out = np.zeros((len(rows), width) + rows[0].shape[1:])
    for i, r in enumerate(rows):
        out[i, :len(r)] = r
        out[i, len(r):] = r[-1] if fill is None else fill
    return out


def _map_lanes(scene: Scene) -> dict:
    """Per-map lane arrays, cached on the map: every lane's own centre polyline (for the
    distance to the ego) and the polylines of its *chain* (the lane with its first predecessors
    and successors joined, ~1 m spacing), so that a lane token describes the road ahead whether
    the map cuts it into 40 m lanelets (exiD, SinD) or keeps 500 m lanes (highD)."""
    cache = map_index.derived(scene.map)
    if "features.lanes" in cache:
        return cache["features.lanes"]
    by_id = scene.map.lanes
    lanes = list(by_id.values())
    index = {ln.id: i for i, ln in enumerate(lanes)}
    lens = np.array([max(ln.length_m, 1e-3) for ln in lanes]) if lanes else np.zeros(0)
    npts = [int(np.clip(np.ceil(n) + 1, 2, 2000)) for n in lens]
    res = [[_resample(np.asarray(poly, np.float64), q)  # each lane once: centre, left, right
            for poly in (ln.centerline, ln.left, ln.right)] for ln, q in zip(lanes, npts)]
    own = [r[0] for r in res]
    base, spans = np.zeros(len(lanes)), []
    c_rows, l_rows, r_rows, s_rows = [], [], [], []
    for i, ln in enumerate(lanes):  # once per map
        parts: dict[str, list[Any]] = {k: [] for k in ("c", "l", "r", "s")}
        start, span = 0.0, []
        for lid in _chain(by_id, ln.id, LANE_BACK_M, LANE_AHEAD_M):
            j = index[lid]
            skip = 1 if parts["c"] else 0  # the joint point appears once
            for key, arr in zip(("c", "l", "r"), res[j]):
                parts[key].append(arr[skip:])
            parts["s"].append(start + np.linspace(0.0, lens[j], npts[j])[skip:])
            if lid == ln.id:
                base[i] = start
            span.append((j, start, start + lens[j]))
            start += lens[j]
        c_rows.append(np.concatenate(parts["c"]))
        l_rows.append(np.concatenate(parts["l"]))
        r_rows.append(np.concatenate(parts["r"]))
        s_rows.append(np.concatenate(parts["s"]))
        spans.append(span)
    q_own = max((len(o) for o in own), default=2)
    q_ch = max((len(c) for c in c_rows), default=2)
    attrs = np.array([[(ln.speed_limit_mps or 0.0) / 30.0, float(ln.speed_limit_mps is not None),
                       0.0, float(ln.in_intersection)] for ln in lanes], np.float64).reshape(-1, 4)
    own_s = [np.linspace(0.0, n, len(o)) for o, n in zip(own, lens)]
    out = dict(ids=np.array([ln.id for ln in lanes], np.int64), length=lens, attrs=attrs,
               centre=_pad_rows(own, q_own), s=_pad_rows(own_s, q_own, np.inf),
               npts=np.array([len(o) for o in own], int),
               chain_centre=_pad_rows(c_rows, q_ch), chain_left=_pad_rows(l_rows, q_ch),
               chain_right=_pad_rows(r_rows, q_ch), chain_s=_pad_rows(s_rows, q_ch, np.inf),
               chain_npts=np.array([len(c) for c in c_rows], int),
               chain_length=np.array([r[-1] for r in s_rows]) if s_rows else np.zeros(0),
               chain_base=base, chain_spans=spans)
    cache["features.lanes"] = out
    return out


def _interp_rows(s_rows: np.ndarray, v_rows: np.ndarray, npts: np.ndarray,
                 q: np.ndarray) -> np.ndarray:
    """Row-wise linear interpolation: s [R, Q] (inf padded), values [R, Q, C], queries [R, P]."""
    r, qmax = s_rows.shape
    idx = np.stack([np.searchsorted(s_rows[i, :npts[i]], q[i]) for i in range(r)]) if r else \
        np.zeros((0, q.shape[1]), int)
    hi = np.clip(idx, 1, np.maximum(npts - 1, 1)[:, None])
    lo = hi - 1
    rows = np.arange(r)[:, None]
    s0, s1 = s_rows[rows, lo], s_rows[rows, hi]
    w = np.clip((q - s0) / np.maximum(s1 - s0, 1e-9), 0.0, 1.0)[..., None]
    return v_rows[rows, lo] * (1 - w) + v_rows[rows, hi] * w


def _components(scene: Scene) -> dict[int, int]:
    """Connected components of the lane graph (successor, predecessor and adjacency links,
    undirected): ``{lane id: component label}``, cached on the map."""
    cache = map_index.derived(scene.map)
    if "features.components" not in cache:
        lanes = scene.map.lanes
        parent = {i: i for i in lanes}

        def root(i):
            while parent[i] != i:
                parent[i] = parent[parent[i]]
                i = parent[i]
            return i

        for ln in lanes.values():
            for j in (*ln.successors, *ln.predecessors, ln.adjacent_left, ln.adjacent_right):
                if j is not None and j in lanes:
                    parent[root(ln.id)] = root(j)
        cache["features.components"] = {i: root(i) for i in lanes}
    return cache["features.components"]


def ego_road(scene: Scene, x: float, y: float) -> set[int] | None:
    """Lane ids of the ego's road: the lane-graph components under the ego at (x, y) (the
    nearest lane's if it is on none). None when the map is one component (nothing to cut).

    A road the lane graph does not connect to the ego's, such as the other carriageway of a
    divided motorway, is left out of the model's context (lanes and the agents on them).
    """
    comp = _components(scene)
    if len(set(comp.values())) <= 1:
        return None
    xy = np.array([x, y])
    here = map_index.lanes_at(scene.map, xy) or [map_index.nearest_lane(scene.map, xy)]
    labels = {comp[i] for i in here}
    return {i for i, c in comp.items() if c in labels}


def _off_road_agents(scene: Scene, road: set[int], x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """[N] bool: the point lies on some lane and on none of ``road``'s lanes."""
    tree, ids = map_index.lane_tree(scene.map)
    pt_idx, lane_idx = tree.query(shapely.points(np.stack([x, y], -1)), predicate="intersects")
    on_any = np.zeros(len(x), bool)
    on_road = np.zeros(len(x), bool)
    on_any[pt_idx] = True
    ok = np.array([ids[int(k)] in road for k in lane_idx], bool)
    on_road[pt_idx[ok]] = True
    return on_any & ~on_road


def _lane_features(scene: Scene, ox: float, oy: float, c: float, s: float,
                   road: set[int] | None = None):
    """Nearest lanes (of ``road`` when given) as ``[L, P, 8]`` features, ``[L, 4]``
    attributes and ``[L]`` mask."""
    ml = _map_lanes(scene)
    feats = np.zeros((MAX_LANES, LANE_POINTS, LANE_FEATURES), np.float32)
    attrs = np.zeros((MAX_LANES, LANE_ATTRS), np.float32)
    mask = np.zeros(MAX_LANES, bool)
    if len(ml["ids"]) == 0:
        return feats, attrs, mask
    # continuous projection of the ego onto every lane's centre polyline (segments [NL, Q-1])
    a, b = ml["centre"][:, :-1], ml["centre"][:, 1:]
    ab = b - a
    ap = np.array([ox, oy]) - a
    u = np.clip((ap * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-12), 0.0, 1.0)
    d = np.hypot(*(ap - u[..., None] * ab).transpose(2, 0, 1))
    d = np.where(np.isfinite(ml["s"][:, 1:]), d, np.inf)  # padding segments
    j = d.argmin(1)
    rows = np.arange(len(j))
    dmin = d[rows, j]
    near = dmin < LANE_RADIUS_M
    if road is not None:
        near &= np.isin(ml["ids"], list(road))
    cand = np.flatnonzero(near)
    cand = cand[np.argsort(dmin[cand], kind="stable")]
    if len(cand) == 0:
        return feats, attrs, mask
    jc = j[cand]
    s_own = ml["s"][cand, jc] + u[cand, jc] * (ml["s"][cand, jc + 1] - ml["s"][cand, jc])
    s_star = ml["chain_base"][cand] + s_own  # the ego's projection in chain coordinates
    lo = np.maximum(s_star - LANE_BACK_M, 0.0)
    hi = np.minimum(s_star + LANE_AHEAD_M, ml["chain_length"][cand])
    # one token per stretch of road: drop a lane already covered by a nearer lane's window
    keep: Any  # indices into cand, then their array
    keep, covered = [], set()
    for k, i in enumerate(cand):
        if int(i) in covered:
            continue
        if len(keep) == MAX_LANES:
            break
        keep.append(k)
        covered |= {j for j, a, b in ml["chain_spans"][i] if b > lo[k] and a < hi[k]}
    keep = np.array(keep, int)
    cand, lo, hi = cand[keep], lo[keep], hi[keep]
    q = lo[:, None] + (hi - lo)[:, None] * np.linspace(0.0, 1.0, LANE_POINTS)[None]
    vals = np.concatenate([ml["chain_centre"][cand], ml["chain_left"][cand],
                           ml["chain_right"][cand]], -1)
    pts = _interp_rows(ml["chain_s"][cand], vals, ml["chain_npts"][cand], q)  # [n, P, 6]
    origin = np.array([ox, oy])
    cen = _rot(pts[..., 0:2] - origin, c, s)
    lft = _rot(pts[..., 2:4] - pts[..., 0:2], c, s)
    rgt = _rot(pts[..., 4:6] - pts[..., 0:2], c, s)
    dirv = np.gradient(cen, axis=1)
    dirv = dirv / np.maximum(np.linalg.norm(dirv, axis=-1, keepdims=True), 1e-6)
    n = len(cand)
    feats[:n] = np.concatenate([cen, lft, rgt, dirv], -1)
    attrs[:n] = ml["attrs"][cand]
    route = set(scene.route)
    attrs[:n, 2] = [float(int(i) in route) for i in ml["ids"][cand]]
    mask[:n] = True
    return feats, attrs, mask


def featurize(scene: Scene, with_target: bool = True) -> SceneTensors:
    """Build the ego-centric model inputs (and targets from the recorded future) of ``scene``.

    Neighbours are the agents observed at the current step within ``NEIGHBOUR_RADIUS_M`` of the
    ego, nearest first; the first ``PRED_NEIGHBOURS`` of them are the predicted agents.

    Args:
        scene: the scene; only steps up to ``scene.current`` feed the inputs.
        with_target: also fill ``target``/``target_mask`` from the recorded future (else only
            the current state at step 0).
    """
    cur, hs = scene.current, HISTORY_STEPS
    e = scene.ego.states()[0, cur]
    ox, oy, oh = float(e[0]), float(e[1]), float(e[2])
    c, s = np.cos(oh), np.sin(oh)
    ag = scene.agents
    road = ego_road(scene, ox, oy) if EGO_ROAD_ONLY else None
    # 1. neighbour selection (observed now, nearest first; not on another road's lanes)
    if ag.num_agents:
        dist = np.hypot(ag.x[:, cur] - ox, ag.y[:, cur] - oy)
        ok = ag.valid[:, cur] & (dist < NEIGHBOUR_RADIUS_M)
        if road is not None and ok.any():
            idx = np.flatnonzero(ok)
            ok[idx[_off_road_agents(scene, road, ag.x[idx, cur], ag.y[idx, cur])]] = False
        sel = np.flatnonzero(ok)
        sel = sel[np.argsort(dist[sel], kind="stable")][:MAX_NEIGHBOURS]
    else:
        sel = np.zeros(0, int)
    na = 1 + len(sel)
    tr = [scene.ego, ag.select(sel)] if len(sel) else [scene.ego]
    # 2. stacked tracks of the ego + neighbours over history and future, ego frame
    t_lo, t_hi = cur - hs, cur + HORIZON_STEPS + 1
    win = [t.window(t_lo, t_hi) for t in tr]
    x = np.concatenate([w.x for w in win]) - ox
    y = np.concatenate([w.y for w in win]) - oy
    hd = np.concatenate([w.heading for w in win]) - oh
    vx = np.concatenate([w.vx for w in win])
    vy = np.concatenate([w.vy for w in win])
    val = np.concatenate([w.valid for w in win])
    xy = _rot(np.stack([x, y], -1), c, s)
    vxy = _rot(np.stack([vx, vy], -1), c, s)
    cs = np.stack([np.cos(hd), np.sin(hd)], -1)
    a_full = np.concatenate([xy, cs, vxy, val[..., None]], -1) * val[..., None]  # [na, H+T, 7]
    agents = np.zeros((1 + MAX_NEIGHBOURS, hs + 1, AGENT_FEATURES), np.float32)
    agents[:na] = a_full[:, : hs + 1]
    mask = np.zeros(1 + MAX_NEIGHBOURS, bool)
    mask[:na] = True
    length = np.concatenate([t.length for t in tr])
    width = np.concatenate([t.width for t in tr])
    atype = np.concatenate([t.agent_type for t in tr]).astype(np.int8)
    static = np.zeros((1 + MAX_NEIGHBOURS, STATIC_FEATURES), np.float32)
    static[:na, 0], static[:na, 1] = length, width
    static[np.arange(na), 2 + atype.astype(int)] = 1.0
    static[0, -1] = 1.0
    # 3. targets: ego + nearest PRED_NEIGHBOURS, steps 0 (current) .. 80
    k = 1 + PRED_NEIGHBOURS
    nk = min(na, k)
    target = np.zeros((k, HORIZON_STEPS + 1, TARGET_FEATURES), np.float32)
    tmask = np.zeros((k, HORIZON_STEPS + 1), bool)
    fut = np.concatenate([xy, cs], -1)[:nk, hs:]
    fval = val[:nk, hs:]
    if not with_target:
        fval = fval.copy()
        fval[:, 1:] = False
    target[:nk] = fut * fval[..., None]
    tmask[:nk] = fval
    ids = np.full(1 + MAX_NEIGHBOURS, -1, np.int64)
    ids[1:na] = ag.ids[sel]
    size = np.zeros((1 + MAX_NEIGHBOURS, 2), np.float32)
    size[:na, 0], size[:na, 1] = length, width
    types = np.full(1 + MAX_NEIGHBOURS, -1, np.int8)
    types[:na] = atype
    lanes, lattrs, lmask = _lane_features(scene, ox, oy, c, s, road)
    return SceneTensors(agents=agents, agents_static=static, agents_mask=mask, lanes=lanes,
                        lanes_attrs=lattrs, lanes_mask=lmask, target=target, target_mask=tmask,
                        agent_ids=ids, origin=np.array([ox, oy, oh]), agent_size=size,
                        agent_type=types)


def collate(items: list[SceneTensors]) -> SceneTensors:
    """Stack unbatched SceneTensors along a new leading batch axis B."""
    if not items:
        raise ValueError("collate: no SceneTensors given")
    return SceneTensors(**{f.name: np.stack([getattr(it, f.name) for it in items])
                           for f in fields(SceneTensors)})


def as_torch(st: SceneTensors, device: str = "cpu") -> dict:
    """Dict of torch tensors (float32 / bool / int64) of a (batched) SceneTensors."""
    out = {}
    for f in fields(SceneTensors):
        v = getattr(st, f.name)
        t = torch.from_numpy(np.ascontiguousarray(v))
        out[f.name] = (t.float() if v.dtype.kind == "f" and f.name != "origin" else t).to(device)
    return out


def to_local(states: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """Map-frame (x, y, heading, ...) ``[..., >=3]`` -> ego-frame (x, y, cos, sin) ``[..., 4]``."""
    c, s = np.cos(origin[2]), np.sin(origin[2])
    xy = _rot(states[..., :2] - origin[:2], c, s)
    h = states[..., 2] - origin[2]
    return np.concatenate([xy, np.cos(h)[..., None], np.sin(h)[..., None]], -1)


def to_map(local: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """Ego-frame (x, y, cos, sin) ``[..., 4]`` -> map-frame (x, y, heading) ``[..., 3]``."""
    c, s = np.cos(origin[2]), np.sin(origin[2])
    x = origin[0] + c * local[..., 0] - s * local[..., 1]
    y = origin[1] + s * local[..., 0] + c * local[..., 1]
    h = np.arctan2(local[..., 3], local[..., 2]) + origin[2]
    h = (h + np.pi) % (2 * np.pi) - np.pi
    return np.stack([x, y, h], -1)

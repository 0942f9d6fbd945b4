"""Build the :class:`~diffusearch.types.PlanningContext` of a scene and its torch mirror.

``planning_context(scene, prediction)`` is called once per planning cycle; the guidance loss,
the MCTS reward and the CasADi cost all read the same context.

Torch cost functions receive a :class:`TorchContext`: the same content as tensors, shifted into
a **local frame** whose origin is the ego's current position (``origin_xy``), so that float32
keeps centimetre precision in jerk finite differences far from the map origin. Ego trajectories
handed to torch cost functions are shifted the same way by the compiled stages.
"""

from __future__ import annotations

import dataclasses
import weakref
from dataclasses import dataclass

import numpy as np
import torch

from diffusearch import map_index
from diffusearch.objectives._ops import esdf_corners, vector_corners
from diffusearch.types import (DT_S, HORIZON_STEPS, DirectionGrid, EsdfGrid, PlanningContext,
                               Prediction, Scene)

# Fallback when no lane at the ego (or on its route) has a speed limit: 50 km/h, or the ego's
# current speed when it already drives faster (a recorded human's speed is evidence of the limit).
DEFAULT_SPEED_LIMIT_MPS: float = 50.0 / 3.6
_ROUTE_BACK_M = 30.0  # route polyline kept behind the ego [m]


ESDF_SIZES_M = (120.0, 240.0, 480.0)  # grid sides tried, smallest first; each has 480 cells a side


def esdf_size_for(p0: np.ndarray, ego_xy: np.ndarray) -> tuple[float, float]:
    """(side, resolution) of the smallest grid of :data:`ESDF_SIZES_M` that holds the proposal
    ``ego_xy [T, 2]`` from ``p0`` with a 20 % + 10 m margin (the grid is centred between them and
    snapped to a quarter of its side); the resolution keeps 480 cells a side."""
    ok = np.isfinite(ego_xy).all(-1)
    reach = float(np.hypot(*(ego_xy[ok] - p0).T).max()) if ok.any() else 0.0
    need = 1.2 * reach + 10.0
    for size in ESDF_SIZES_M:
        if 0.5 * need <= _max_centre_shift(size):
            return size, size / 480.0
    return ESDF_SIZES_M[-1], ESDF_SIZES_M[-1] / 480.0


def planning_context(scene: Scene, prediction: Prediction, *, esdf_size_m: float | None = None,
                     esdf_resolution_m: float | None = None) -> PlanningContext:
    """Everything the objectives need for one planning cycle, in the map frame.

    Args:
        scene: the current scene (``scene.current`` is the present).
        prediction: joint prediction; its agents give the boxes ``[M, T, 5]`` and validity.
        esdf_size_m: side of the square ESDF grid [m]; the grid is centred between the ego and
            the far end of the proposal (the ego stays >= 10 m inside), and outside it the
            lookup is clamped to the border value. Default: :func:`esdf_size_for` (120, 240 or
            480 m, so that an 8 s motorway proposal stays on the grid). The grid is the signed
            distance of :func:`diffusearch.map_index.planning_area`: the drivable area with the
            road continued past the lane ends where a recorded map is cut off.
        esdf_resolution_m: ESDF grid spacing [m] (default: the side / 480).
    Returns:
        A :class:`PlanningContext` (speed limit: the ego lane's, else the next route lane's,
        else ``max(DEFAULT_SPEED_LIMIT_MPS, current ego speed)``).
    """
    s0 = np.asarray(scene.ego_state, np.float64)
    boxes, valid = _agents(prediction)
    esdf = _esdf_for(scene, s0, prediction, esdf_size_m, esdf_resolution_m)
    lane_ids = _ego_lanes(scene)
    return PlanningContext(
        ego_state0=s0, vehicle=scene.vehicle, agent_boxes=boxes, agent_valid=valid, esdf=esdf,
        speed_limit_mps=_speed_limit(scene, lane_ids),
        route_centerline=_route_centerline(scene, lane_ids), dt_s=prediction.dt_s,
        lane_direction=map_index.lane_direction(scene.map), scene=scene)


def with_prediction(ctx: PlanningContext, prediction: Prediction, *,
                    esdf_size_m: float | None = None,
                    esdf_resolution_m: float | None = None) -> PlanningContext:
    """The cycle's context ``ctx`` given a new joint prediction: its agents, and the ESDF grid
    that :func:`planning_context` would choose for its ego plan (the same cached tiles when
    the grid does not move). The route, speed limit and ego state are kept, so
    ``with_prediction(planning_context(scene, a), b)`` equals ``planning_context(scene, b)``.
    """
    if ctx.scene is None:
        raise ValueError("with_prediction: the context has no scene (built without one)")
    boxes, valid = _agents(prediction)
    esdf = _esdf_for(ctx.scene, ctx.ego_state0, prediction, esdf_size_m, esdf_resolution_m)
    return dataclasses.replace(ctx, agent_boxes=boxes, agent_valid=valid, esdf=esdf,
                               dt_s=prediction.dt_s)


def _agents(prediction: Prediction) -> tuple[np.ndarray, np.ndarray]:
    """Agent boxes ``[M, T, 5]`` (0 where invalid, never NaN) and validity ``[M, T]``."""
    if prediction.agents.ndim != 3 or prediction.agents.shape[-1] != 4:
        raise ValueError(f"planning_context: prediction.agents must be [M, T, 4], "
                         f"got {prediction.agents.shape}")
    if prediction.agent_valid.shape != prediction.agents.shape[:2]:
        raise ValueError(f"planning_context: prediction.agent_valid {prediction.agent_valid.shape} "
                         f"!= agents {prediction.agents.shape[:2]}")
    boxes = prediction.agent_boxes().astype(np.float64)
    valid = prediction.agent_valid.astype(bool) & np.isfinite(boxes).all(-1)
    return np.where(valid[..., None], boxes, 0.0), valid


def _esdf_for(scene: Scene, s0: np.ndarray, prediction: Prediction, size_m: float | None,
              resolution_m: float | None) -> EsdfGrid:
    """The ESDF grid around the ego and its planned path (sizes: :func:`planning_context`)."""
    ego_xy = np.asarray(prediction.ego, np.float64)[:, :2]
    if size_m is None:
        size_m, auto_res = esdf_size_for(s0[:2], ego_xy)
        resolution_m = resolution_m or auto_res
    elif resolution_m is None:
        resolution_m = 0.25
    centre = _esdf_centre(s0[:2], ego_xy, size_m)
    return map_index.esdf(scene.map, centre, size_m=size_m, resolution_m=resolution_m)


def _max_centre_shift(size_m: float) -> float:
    """How far the grid centre may be from a point that must stay 10 m inside the grid:
    map_index.esdf snaps the centre to size/4 (up to size/8 per axis)."""
    return 0.5 * size_m - (size_m / 8) * np.sqrt(2.0) - 10.0


def _esdf_centre(p0: np.ndarray, ego_xy: np.ndarray, size_m: float) -> np.ndarray:
    """Centre between the ego and the proposal's farthest point, keeping the ego inside."""
    ok = np.isfinite(ego_xy).all(-1)
    if not ok.any():
        return p0
    far = ego_xy[ok][np.argmax(np.hypot(*(ego_xy[ok] - p0).T))]
    shift = 0.5 * (far - p0)
    max_shift = max(_max_centre_shift(size_m), 0.0)
    n = float(np.hypot(*shift))
    return p0 + (shift * (max_shift / n) if n > max_shift else shift)


def _ego_lanes(scene: Scene) -> list[int]:
    """Lanes at the ego position, route lanes first, then by heading agreement."""
    s0 = scene.ego_state
    ids = map_index.lanes_at(scene.map, s0[:2])
    route = set(scene.route)
    return sorted(ids, key=lambda i: (i not in route,
                                      scene.map.lanes[i].heading_error(s0[:2], s0[2])))


def _speed_limit(scene: Scene, lane_ids: list[int]) -> float:
    lanes = scene.map.lanes
    candidates = list(lane_ids)
    if scene.route:  # the next route lanes after the ego's, then the whole route
        start = next((scene.route.index(i) for i in lane_ids if i in scene.route), 0)
        candidates += list(scene.route[start:]) + list(scene.route[:start])
    for i in candidates:
        v = lanes[i].speed_limit_mps
        if v is not None and np.isfinite(v) and v > 0:
            return float(v)
    return float(max(DEFAULT_SPEED_LIMIT_MPS, abs(scene.ego_state[3])))


def _continuation(end: np.ndarray, c: np.ndarray) -> np.ndarray:
    """The points of the next route lane's centre line ``c`` that continue a polyline ending at
    ``end``: all but the shared first point of a successor; of a lane changed into (it starts
    beside the previous lane, not at its end) only the part ahead of ``end``, so the route
    never runs backwards."""
    if np.allclose(c[0], end, atol=1e-3):
        return c[1:]
    j = int(np.argmin(np.hypot(*(c - end).T)))
    ahead = c[min(j + 1, len(c) - 1)] - c[max(j - 1, 0)]
    if np.dot(c[j] - end, ahead) <= 0:
        j += 1
    return c[j:]


def _route_centerline(scene: Scene, lane_ids: list[int]) -> np.ndarray:
    """Centre polyline ``[P, 2]`` of the route (or the ego lane and its first successors),
    trimmed to the part from 30 m behind the ego to the reach of the horizon."""
    lanes = scene.map.lanes
    s0 = scene.ego_state
    seq = list(scene.route)
    if not seq and lane_ids:  # follow first successors from the ego lane
        seq = [lane_ids[0]]
        while lanes[seq[-1]].successors and len(seq) < 50:
            nxt = lanes[seq[-1]].successors[0]
            if nxt in seq:
                break
            seq.append(nxt)
    if not seq:  # off the map: a straight line along the ego heading
        d = np.array([np.cos(s0[2]), np.sin(s0[2])])
        reach = 10.0 + HORIZON_STEPS * DT_S * (abs(s0[3]) + 10.0)
        return np.stack([s0[:2] - _ROUTE_BACK_M * d, s0[:2] + reach * d])
    parts = [lanes[seq[0]].centerline]
    for i in seq[1:]:
        part = _continuation(parts[-1][-1], lanes[i].centerline)
        if len(part):
            parts.append(part)
    line = np.concatenate(parts).astype(np.float64)
    seg = np.hypot(*np.diff(line, axis=0).T)
    keep = np.r_[True, seg > 1e-6]
    line = line[keep]
    arc = np.r_[0.0, np.cumsum(np.hypot(*np.diff(line, axis=0).T))]
    k = int(np.argmin(np.hypot(*(line - s0[:2]).T)))
    reach = 10.0 + HORIZON_STEPS * DT_S * (abs(s0[3]) + 10.0)
    sel = (arc >= arc[k] - _ROUTE_BACK_M) & (arc <= arc[k] + reach)
    lo, hi = np.flatnonzero(sel)[[0, -1]]
    lo, hi = max(lo - 1, 0), min(hi + 1, len(line) - 1)
    out = line[lo:hi + 1]
    return out if len(out) >= 2 else line[-2:]


# ----------------------------------------------------------------------------- torch mirror
@dataclass(frozen=True)
class TorchContext:
    """Tensors of a :class:`PlanningContext` in the local frame (origin = ego's current xy).

    Attributes:
        origin_xy: [2] float64 numpy, map-frame position of the local origin [m].
        ego_state0: [4] current ego state, local frame.
        ego_size: [2] ego (length, width) [m].
        agent_boxes: [M, T, 5] or [B, M, T, 5] agent boxes, local frame.
        agent_valid: [M, T] or [B, M, T] bool.
        esdf_values: [H, W] signed distance [m] (negative inside the drivable area).
        esdf_quad: [H * W, 4] the four bilinear neighbours of each cell (one gather per lookup).
        esdf_origin: [2] local position of ``esdf_values[0, 0]`` [m].
        esdf_inv_res: [] 1 / resolution [1/m].
        speed_limit_mps: [] speed limit [m/s].
        route_centerline: [P, 2] route centre polyline, local frame.
        lane_dir_quad: [H * W, 4, 2] bilinear neighbours of the lane-direction grid
            (``PlanningContext.lane_direction``; a zero grid where the context has none).
        lane_dir_shape: (H, W); lane_dir_origin: [2] local position of its cell (0, 0) [m];
        lane_dir_inv_res: [] 1 / its resolution [1/m].
        dt_s: step [s] (a Python float: constant across scenes).
        source: the numpy :class:`PlanningContext` (for user terms; not traced by compile).
    """

    origin_xy: np.ndarray
    ego_state0: torch.Tensor
    ego_size: torch.Tensor
    agent_boxes: torch.Tensor
    agent_valid: torch.Tensor
    esdf_values: torch.Tensor
    esdf_quad: torch.Tensor
    esdf_origin: torch.Tensor
    esdf_inv_res: torch.Tensor
    speed_limit_mps: torch.Tensor
    route_centerline: torch.Tensor
    lane_dir_quad: torch.Tensor
    lane_dir_shape: tuple[int, int]
    lane_dir_origin: torch.Tensor
    lane_dir_inv_res: torch.Tensor
    dt_s: float = DT_S
    source: PlanningContext | None = None

    def with_agents(self, agent_boxes, agent_valid=None) -> "TorchContext":
        """Replace the agent boxes (map frame, ``[M,T,5]`` or ``[B,M,T,5]`` torch)."""
        b = agent_boxes.to(self.ego_state0.dtype)
        off = torch.as_tensor(self.origin_xy, dtype=b.dtype, device=b.device)
        b = torch.cat([b[..., :2] - off, b[..., 2:]], dim=-1)
        if agent_valid is None:
            same = tuple(self.agent_valid.shape) == tuple(b.shape[-3:-1])
            agent_valid = (self.agent_valid if same
                           else torch.ones(b.shape[:-1], dtype=torch.bool, device=b.device))
        v = torch.as_tensor(agent_valid, dtype=torch.bool, device=b.device)
        return dataclasses.replace(self, agent_boxes=b, agent_valid=v)


_TORCH_CONTEXTS: "weakref.WeakValueDictionary" = weakref.WeakValueDictionary()


def torch_context(ctx: PlanningContext, dtype=None, device=None) -> TorchContext:
    """Convert a :class:`PlanningContext` to a :class:`TorchContext` (default float32, cpu).

    While a converted context is alive (e.g. held by a guidance closure), converting the same
    ``ctx`` again returns it (the tensors are never modified in place).
    """
    dtype = torch.float32 if dtype is None else dtype
    key = (id(ctx), str(dtype), str(device))
    hit = _TORCH_CONTEXTS.get(key)
    if hit is not None and hit.source is ctx:
        return hit
    out = _torch_context(ctx, dtype, device)
    _TORCH_CONTEXTS[key] = out
    return out


_GRID_TENSORS: dict = {}  # (kind, id(grid), dtype, device) -> (weakref to grid, tensors)
_GRID_TENSORS_MAX = 8


def _grid_tensors(kind: str, g, dtype, device, convert):
    """``convert(values tensor)`` of a map grid, cached per grid object (never modified in
    place): the FIFO cache that the ESDF and lane-direction grids share."""
    key = (kind, id(g), str(dtype), str(device))
    hit = _GRID_TENSORS.get(key)
    if hit is not None and hit[0]() is g:
        return hit[1]
    out = convert(torch.as_tensor(np.asarray(g.values, np.float64), dtype=dtype, device=device))
    while len(_GRID_TENSORS) >= _GRID_TENSORS_MAX:
        _GRID_TENSORS.pop(next(iter(_GRID_TENSORS)))
    _GRID_TENSORS[key] = (weakref.ref(g), out)
    return out


def _esdf_tensors(g: EsdfGrid, dtype, device):
    """``(values [H, W], quad [H*W, 4])`` tensors of an ESDF grid, cached per grid object.

    ``map_index.esdf`` returns the same grid object for every planning cycle whose snapped centre is
    the same, so consecutive closed-loop steps (and the model's guidance context next to the
    planner's) share one conversion (~3.5 ms for a 481 x 481 grid).
    """
    return _grid_tensors("esdf", g, dtype, device, lambda v: (v, esdf_corners(v)))


def _direction_tensors(g: DirectionGrid, dtype, device):
    """``quad [H*W, 4, 2]`` of a lane-direction grid, cached per grid object (one per map)."""
    return _grid_tensors("direction", g, dtype, device, vector_corners)


def _torch_context(ctx: PlanningContext, dtype, device) -> TorchContext:
    o = np.asarray(ctx.ego_state0[:2], np.float64)

    def t(a):
        return torch.as_tensor(np.asarray(a, np.float64), dtype=dtype, device=device)

    boxes = np.asarray(ctx.agent_boxes, np.float64).reshape(-1, *np.shape(ctx.agent_boxes)[-2:])
    boxes = boxes.reshape(np.shape(ctx.agent_boxes)).copy()
    boxes[..., :2] -= o
    valid = np.asarray(ctx.agent_valid, bool)
    boxes[~valid] = 0.0
    s0 = np.asarray(ctx.ego_state0, np.float64).copy()
    s0[:2] -= o
    g: EsdfGrid = ctx.esdf
    values, quad = _esdf_tensors(g, dtype, device)
    d: DirectionGrid = (ctx.lane_direction if ctx.lane_direction is not None
                         else map_index.NO_LANE_DIRECTION)
    return TorchContext(
        origin_xy=o, ego_state0=t(s0), ego_size=t([ctx.vehicle.length_m, ctx.vehicle.width_m]),
        agent_boxes=t(boxes), agent_valid=torch.as_tensor(valid, device=device),
        esdf_values=values, esdf_quad=quad,
        esdf_origin=t(np.asarray(g.origin_xy, np.float64) - o),
        esdf_inv_res=t(1.0 / g.resolution_m), speed_limit_mps=t(ctx.speed_limit_mps),
        route_centerline=t(np.asarray(ctx.route_centerline, np.float64) - o),
        lane_dir_quad=_direction_tensors(d, dtype, device),
        lane_dir_shape=(int(d.values.shape[0]), int(d.values.shape[1])),
        lane_dir_origin=t(np.asarray(d.origin_xy, np.float64) - o),
        lane_dir_inv_res=t(1.0 / d.resolution_m), dt_s=float(ctx.dt_s), source=ctx)

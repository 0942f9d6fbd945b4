"""Per-call numbers of the refiner's problem: initial guess, bounds and parameters.

Everything is expressed in the *local frame*: the map frame shifted by the current ego position
(no rotation, so that headings and the ESDF grid's axes are unchanged).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from diffusearch.dynamics import center_to_rear
from diffusearch.objectives._ops import FAR_M, FOOTPRINT_UNITS
from diffusearch.refiners.casadi.config import CasadiConfig
from diffusearch.refiners.casadi.ocp import NU, NZ, Ocp, esdf_points
from diffusearch.types import EsdfGrid

_FAR_LOCAL_M = 1.0e3  # where empty agent slots are parked (local frame): never within reach


def inputs(ocp: Ocp, state0: np.ndarray, proposal: np.ndarray, context, cfg: CasadiConfig,
           start=None):
    """(x0, lbx, ubx, p) of one solve: the warm start (``start``, a :func:`warm_start` result;
    default: the proposal's), the bounds of the vehicle, the parameters of the world (agent
    slots and ESDF at the warm start; the regularisers' reference is the proposal), and the
    frozen normalisers and objective scale evaluated at the warm start."""
    vehicle = context.vehicle
    origin = state0[:2].copy()
    nodes_u, rates, rear = start or warm_start(state0, proposal, vehicle, cfg)
    w0, ws_traj = primal_guess(ocp, nodes_u, rates, rear, vehicle, origin)
    lbx, ubx = bounds(ocp, state0, vehicle, origin, cfg)
    values = {"vehicle": [vehicle.wheelbase_m, vehicle.rear_axle_to_center_m, vehicle.length_m,
                          vehicle.width_m],
              "proposal": np.column_stack([proposal[:, :2] - origin, -np.sin(proposal[:, 2]),
                                           np.cos(proposal[:, 2]), proposal[:, 3]]),
              "normalisers": [1.0, 1.0], "scale": 1.0,
              "road": [state0[3], context.speed_limit_mps], "start": [0.0, 0.0, state0[2]]}
    ws_checked = ws_traj[ocp.checked]
    if "collision" in ocp.own:
        values["agents"] = agent_slots(context, [ws_checked, proposal[ocp.checked]],
                                       ocp.checked, origin, cfg)
    if "drivable" in ocp.own and cfg.esdf_model == "spline":
        values.update(esdf_grid(cfg, context, origin))
    elif "drivable" in ocp.own:
        values["esdf"] = esdf_models(context, ws_checked, origin)
    values.update(twin_values(ocp, context, origin))
    p = parameter_vector(ocp, values)
    # frozen normalisers: the warm start's count of pairs inside the radius / violating steps
    v_coll, v_drv, _, *v_slack = (np.asarray(v, np.float64).ravel() for v in ocp.probe(w0, p))
    values["normalisers"] = [max(1.0, float(np.sum(v_coll > 0))),
                             max(1.0, float(np.sum(v_drv.reshape(-1, 8).max(1, initial=-1) > 0)))]
    slack_guess(ocp, w0, dict(zip((name for name, _ in ocp.slack_items), v_slack)))
    p = parameter_vector(ocp, values)
    # the objective divided by its value at the warm start: the tolerances become relative
    values["scale"] = max(float(ocp.probe(w0, p)[2]), cfg.cost_scale_floor)
    return w0, lbx, ubx, parameter_vector(ocp, values)


def warm_start(state0, proposal, vehicle, cfg: CasadiConfig, lookahead: int = 5):
    """The proposal's inputs as the problem holds them, and their rollout (the initial guess).

    A tracking controller run along the simulated bicycle (so that the guess stays on the
    proposal), step by step: the acceleration that reaches the proposal's rear-axle position
    ``lookahead`` steps ahead at constant acceleration and the pure-pursuit steering towards
    it, clipped to the actuator limits (braking to what the jerk limit can unwind before
    standstill) and the changes to the jerk and steering-rate limits. (The one-step inversion
    :func:`dynamics.actions_from_trajectory` is not usable here: the proposals' own jerk and
    steering rate are often far beyond those limits, and clipped it oscillates.) With
    ``substeps`` k > 1 the node actions are the controller's every k steps and the rates their
    slopes; the nodes are its states there (multiple shooting: small gaps, no drift).

    Returns:
        node actions [N+1, 2], rates [N, 2], rear-axle states [T+1, 4] (map frame, step 0 the
        current one; the speed never below 0).
    """
    k, dt = cfg.substeps, 0.1
    off, wb = vehicle.rear_axle_to_center_m, vehicle.wheelbase_m
    tgt = center_to_rear(np.asarray(proposal, np.float64), off)[:, :2].tolist()
    x, y, psi, v = (float(q) for q in center_to_rear(np.asarray(state0, np.float64), off))
    a_lo, a_hi = -vehicle.max_decel_mps2, vehicle.max_accel_mps2
    d_lim = vehicle.max_steer_rad
    da, dd = cfg.max_jerk_mps3 * dt, vehicle.max_steer_rate_radps * dt
    t_all = len(tgt)
    acts = np.zeros((t_all + 1, 2))
    states = np.zeros((t_all + 1, 4))
    states[0] = x, y, psi, v
    a_prev = d_prev = None
    for t in range(t_all + 1):  # sequential: the controller runs along the simulated state
        i = min(t + lookahead, t_all) - 1  # the target lookahead steps ahead
        tau = max(i + 1 - t, 1) * dt
        c, s = math.cos(psi), math.sin(psi)
        dx, dy = tgt[i][0] - x, tgt[i][1] - y
        along, lat = dx * c + dy * s, -dx * s + dy * c
        a = min(max(2.0 * (along - v * tau) / tau**2, a_lo), a_hi)
        d = math.atan(wb * 2.0 * lat / max(dx * dx + dy * dy, 1e-6)) if along > 0 else 0.0
        d = min(max(d, -d_lim), d_lim)  # pure pursuit
        a = max(a, -math.sqrt(2.0 * cfg.max_jerk_mps3 * max(v, 0.0)))  # unwinds by standstill
        if a_prev is not None:
            a = min(max(a, a_prev - da), a_prev + da)
            d = min(max(d, d_prev - dd), d_prev + dd)
        a = max(a, -v / dt)  # never below standstill
        acts[t] = a_prev, d_prev = a, d
        if t < t_all:  # the bicycle step (dynamics.bicycle_step), scalar
            x, y = x + v * c * dt, y + v * s * dt
            psi = psi + v * math.tan(d) / wb * dt
            v = max(v + a * dt, 0.0)
            states[t + 1] = x, y, psi, v
    states[:, 2] = np.unwrap(states[:, 2])
    nodes = acts[::k]
    return nodes, np.diff(nodes, axis=0) / (k * dt), states


def retimed(state0: np.ndarray, proposal: np.ndarray, factor: float,
            ramp_s: float = 2.0) -> np.ndarray:
    """The proposal's path driven with its speed scaled by ``factor`` (blended in with a
    smoothstep over ``ramp_s``): centre states [T, 4] (heading and position interpolated along
    the path's arc length). A braking alternative to start from when the proposal collides."""
    pts = np.concatenate([np.asarray(state0, np.float64)[None], proposal])  # [T+1, 4]
    seg = np.hypot(*np.diff(pts[:, :2], axis=0).T)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    u = np.clip(0.1 * np.arange(1, proposal.shape[0] + 1) / ramp_s, 0.0, 1.0)
    alpha = 1.0 + (factor - 1.0) * u * u * (3.0 - 2.0 * u)
    target = np.cumsum(alpha * seg)
    head = np.unwrap(pts[:, 2])
    out = np.stack([np.interp(target, arc, pts[:, 0]), np.interp(target, arc, pts[:, 1]),
                    np.interp(target, arc, head), alpha * proposal[:, 3]], -1)
    return out


def rollout_fast(state0, actions: np.ndarray, vehicle) -> np.ndarray:
    """:func:`dynamics.rollout` of one plan (centre states [T, 4] of actions [T, 2]) in scalar
    Python: the same equations, clipping and speed clamp, ~10x faster for one trajectory."""
    off, wb = vehicle.rear_axle_to_center_m, vehicle.wheelbase_m
    x, y, psi, v = (float(q) for q in center_to_rear(np.asarray(state0, np.float64), off))
    a_lo, a_hi, d_lim = -vehicle.max_decel_mps2, vehicle.max_accel_mps2, vehicle.max_steer_rad
    out = np.zeros((actions.shape[0], 4))
    for t, (a, d) in enumerate(np.asarray(actions, np.float64).tolist()):
        a, d = min(max(a, a_lo), a_hi), min(max(d, -d_lim), d_lim)
        x, y = x + v * math.cos(psi) * 0.1, y + v * math.sin(psi) * 0.1
        psi = psi + v * math.tan(d) / wb * 0.1
        v = max(v + a * 0.1, 0.0)
        out[t] = x + off * math.cos(psi), y + off * math.sin(psi), psi, v
    return out


def foh_actions(nodes: np.ndarray, rates: np.ndarray, k: int, dt: float = 0.1) -> np.ndarray:
    """10 Hz actions [N k, 2] of node actions [N+1, 2] and rates [N, 2]: within interval j,
    step i takes ``nodes[j] + i dt rates[j]`` (first-order hold)."""
    i = np.arange(k)[None, :, None] * dt
    return (nodes[:-1, None] + i * rates[:, None]).reshape(-1, 2)


def primal_guess(ocp: Ocp, nodes_u: np.ndarray, rates: np.ndarray, rear: np.ndarray, vehicle,
                 origin) -> tuple[np.ndarray, np.ndarray]:
    """Initial decision vector from :func:`warm_start` and its 10 Hz centre trajectory [T, 4]
    (map frame)."""
    k = ocp.k
    speeds = rear[:-1, 3]  # before each step
    dist = np.concatenate([[0.0], np.cumsum(speeds * 0.1)])[::k]
    nodes = rear[::k]
    w0 = np.zeros(ocp.nw)
    for j in range(ocp.n + 1):
        i = ocp.z_index(j)
        w0[i:i + 4] = nodes[j] - [origin[0], origin[1], 0.0, 0.0]
        w0[i + 4:i + 6] = nodes_u[j]
        w0[i + 6] = dist[j]
        if j < ocp.n:
            w0[i + NZ:i + NZ + NU] = rates[j]
    centre = rear[1:].copy()
    centre[:, 0] += vehicle.rear_axle_to_center_m * np.cos(rear[1:, 2])
    centre[:, 1] += vehicle.rear_axle_to_center_m * np.sin(rear[1:, 2])
    return w0, centre


def slack_guess(ocp: Ocp, w0: np.ndarray, viol: dict) -> None:
    """Set the slacks of ``w0`` (in place) to the violations {term: [T * rows]} at ``w0``."""
    for j in range(ocp.n):
        col = ocp.z_index(j) + NZ + NU
        for name, per in ocp.slack_items:
            w0[col:col + per] = np.maximum(viol[name][j * per:(j + 1) * per], 0.0)
            col += per


def bounds(ocp: Ocp, state0, vehicle, origin, cfg: CasadiConfig) -> tuple[np.ndarray, np.ndarray]:
    """lbx, ubx: the initial rear-axle state fixed, speed, actuator and rate limits, slacks
    >= 0."""
    lo, hi = np.full(ocp.nw, -np.inf), np.full(ocp.nw, np.inf)
    rear0 = center_to_rear(np.asarray(state0, np.float64), vehicle.rear_axle_to_center_m)
    z_lo = [-np.inf, -np.inf, -np.inf, 0.0, -vehicle.max_decel_mps2, -vehicle.max_steer_rad,
            -np.inf]
    z_hi = [np.inf, np.inf, np.inf, vehicle.max_speed_mps, vehicle.max_accel_mps2,
            vehicle.max_steer_rad, np.inf]
    u_lim = [cfg.max_jerk_mps3, vehicle.max_steer_rate_radps]
    for j in range(ocp.n + 1):
        i = ocp.z_index(j)
        lo[i:i + NZ], hi[i:i + NZ] = z_lo, z_hi
        if j < ocp.n:
            lo[i + NZ:i + NZ + NU] = [-u for u in u_lim]
            hi[i + NZ:i + NZ + NU] = u_lim
            lo[i + NZ + NU:i + ocp.stage_len] = 0.0  # slacks
    fixed = rear0 - [origin[0], origin[1], 0.0, 0.0]
    lo[:4], hi[:4] = fixed, fixed
    lo[6], hi[6] = 0.0, 0.0  # distance travelled
    return lo, hi


def agent_slots(context, egos: list, steps: np.ndarray, origin,
                cfg: CasadiConfig) -> np.ndarray:
    """[T_c * S, 6] agent rows per checked step (``steps``, 0-based; ``egos``: ego centre
    states [T_c, 4] there, the warm start and the proposal; local frame): at each the
    ``agent_slots`` valid agents whose boxes come closest to either ego box (within
    ``agent_search_m``), as (x, y, cos h, sin h, half length, half width); empty slots far
    away."""
    t, s = egos[0].shape[0], cfg.agent_slots
    boxes = np.asarray(context.agent_boxes, np.float64)[:, steps]
    valid = np.asarray(context.agent_valid, bool)[:, steps]
    out = np.zeros((t, s, 6))
    out[..., 0], out[..., 1], out[..., 2], out[..., 4:6] = _FAR_LOCAL_M, _FAR_LOCAL_M, 1.0, 0.5
    if boxes.shape[0]:
        v = context.vehicle
        reach_e = 0.5 * np.hypot(v.length_m, v.width_m)
        reach_a = 0.5 * np.hypot(boxes[..., 3], boxes[..., 4])  # [M, T]
        dist = np.min([np.hypot(boxes[..., 0] - e[None, :, 0], boxes[..., 1] - e[None, :, 1])
                       for e in egos], axis=0)
        gap = np.where(valid & (np.abs(boxes[..., 0]) < 0.5 * FAR_M),
                       dist - reach_e - reach_a, np.inf)  # lower bound of the box gap
        order = np.argsort(gap, axis=0, kind="stable")[:s]  # [S', T]
        steps = np.arange(t)
        for j in range(order.shape[0]):
            m = order[j]
            ok = gap[m, steps] < cfg.agent_search_m
            b = boxes[m, steps]  # [T, 5]
            row = np.stack([b[:, 0] - origin[0], b[:, 1] - origin[1], np.cos(b[:, 2]),
                            np.sin(b[:, 2]), 0.5 * b[:, 3], 0.5 * b[:, 4]], -1)
            out[ok, j] = row[ok]
    return out.reshape(t * s, 6)


def esdf_models(context, ego_ws: np.ndarray, origin, step_m: float | None = None) -> np.ndarray:
    """[T_c * 8, 5] the ESDF linearised at the warm start's footprint points ``ego_ws``
    [T_c, 4] (the gradient by central differences of the context's grid), written as an affine
    function of the step's pose (local frame): sd = c0 + gx x + gy y + b cos(h) + e sin(h)."""
    g = context.esdf
    step = step_m or g.resolution_m
    v = context.vehicle
    c, s = np.cos(ego_ws[:, 2:3]), np.sin(ego_ws[:, 2:3])
    ox, oy = FOOTPRINT_UNITS[:, 0] * v.length_m, FOOTPRINT_UNITS[:, 1] * v.width_m
    px = ego_ws[:, 0:1] + ox * c - oy * s  # [T_c, 8]
    py = ego_ws[:, 1:2] + ox * s + oy * c
    pts = np.stack([px, py], -1).reshape(-1, 2)
    val = g.lookup(pts)
    gx = (g.lookup(pts + [step, 0.0]) - g.lookup(pts - [step, 0.0])) / (2 * step)
    gy = (g.lookup(pts + [0.0, step]) - g.lookup(pts - [0.0, step])) / (2 * step)
    loc = pts - np.asarray(origin, np.float64)
    ox, oy = np.tile(ox, ego_ws.shape[0]), np.tile(oy, ego_ws.shape[0])
    c0 = val - gx * loc[:, 0] - gy * loc[:, 1]  # sd = val + g . (p - pts)
    return np.stack([c0, gx, gy, gx * ox + gy * oy, gy * ox - gx * oy], -1)


def esdf_grid(ocp_cfg: CasadiConfig, context, origin) -> dict:
    """The problem's ESDF values (local frame): the context's grid resampled (bilinear) onto
    the problem's grid of ``esdf_size_m`` at ``esdf_resolution_m``, scaled by 2 or 4 (same point
    count) where the context's grid is larger, same centre."""
    g = context.esdf
    n = esdf_points(ocp_cfg)
    x0, x1, y0, y1 = g.extent
    side = max(x1 - x0, y1 - y0)
    scale = next((f for f in (1, 2, 4) if ocp_cfg.esdf_size_m * f >= side - 1e-6), 4)
    res = ocp_cfg.esdf_resolution_m * scale
    start = np.array([0.5 * (x0 + x1), 0.5 * (y0 + y1)]) - 0.5 * (n - 1) * res
    gx, gy = np.meshgrid(start[0] + res * np.arange(n), start[1] + res * np.arange(n))
    values = g.lookup(np.stack([gx, gy], -1))
    o = np.asarray(origin, np.float64)
    return {"esdf_grid": values.ravel(order="C"),
            "esdf_frame": [start[0] - o[0], start[1] - o[1], res]}


def twin_values(ocp: Ocp, context, origin) -> dict:
    """{parameter name: value} of the CasADi context fields the twin terms use (local frame)."""
    if not ocp.cctx_fields:
        return {}
    o = np.asarray(origin, np.float64)
    boxes = np.asarray(context.agent_boxes, np.float64).copy()
    boxes[..., :2] -= o  # far-parked (invalid) agents stay far
    local = dataclasses.replace(
        context, ego_state0=np.asarray(context.ego_state0, np.float64) - [o[0], o[1], 0, 0],
        agent_boxes=boxes, route_centerline=np.asarray(context.route_centerline) - o,
        esdf=_resampled_esdf(context.esdf, ocp.cctx, o))
    vals = ocp.cctx.values(local, fields=tuple(ocp.cctx_fields))
    return {ocp.cctx_fields[name]: v for name, v in vals.items()}


def _resampled_esdf(grid, cctx, origin):
    """The context's ESDF (shifted to the local frame) resampled (bilinear) onto the twin
    context's grid shape and resolution, same centre."""
    h, w = cctx.esdf_shape
    res = cctx.esdf_resolution_m
    x0, x1, y0, y1 = grid.extent
    start = np.array([0.5 * (x0 + x1) - 0.5 * (w - 1) * res, 0.5 * (y0 + y1) - 0.5 * (h - 1) * res])
    gx, gy = np.meshgrid(start[0] + res * np.arange(w), start[1] + res * np.arange(h))
    values = grid.lookup(np.stack([gx, gy], -1)).astype(np.float32)
    return EsdfGrid(origin_xy=start - origin, resolution_m=res, values=values)


def parameter_vector(ocp: Ocp, values: dict) -> np.ndarray:
    """The parameter vector from {parameter name: array} (column-major per parameter)."""
    p = np.zeros(ocp.np_)
    for key, val in values.items():
        off, (rows, cols) = ocp.p_layout[key]
        arr = np.asarray(val, np.float64)
        p[off:off + rows * cols] = np.broadcast_to(arr.reshape(rows, cols) if arr.size == rows * cols
                                                   else arr, (rows, cols)).ravel(order="F")
    return p

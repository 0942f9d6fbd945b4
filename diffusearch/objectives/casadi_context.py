"""CasADi side of the objectives: the context as ``opti.parameter`` s, set once per solve.

``casadi_context(opti, ctx_like)`` creates the parameters once (shapes fixed by ``ctx_like``:
horizon T, at most ``max_agents`` agents, the ESDF grid shape); ``cctx.set_values(opti, ctx)``
fills them for each planning cycle, so one ``ca.Opti`` is built once and solved every step
(STYLE.md principle 9). Everything is in the map frame (CasADi computes in float64).

ESDF: a cubic tensor-product B-spline whose control points are the grid values (Schoenberg
quasi-interpolant; it reproduces affine distance fields exactly, so it errs only near kinks of
the ESDF: see docs/OBJECTIVES.md for the measured bound). Lookups are clamped one cell inside
the grid.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np

from diffusearch.objectives._ops import FAR_M
from diffusearch.objectives.xp import Sym
from diffusearch.types import PlanningContext


@dataclass
class CasadiContext:
    """Opti parameters describing the world (MX) plus fixed sizes.

    Attributes:
        x0: [4] current ego state; ego_size: [2] (length, width) [m].
        agent_x, agent_y, agent_h, agent_len, agent_wid: [T, M] agent boxes (map frame).
        agent_valid: [T, M] 0/1.
        speed_limit_mps: scalar; route_centerline: [P, 2] (resampled to fixed P).
        esdf_coef: [H*W] spline control points; esdf_origin: [2].
        horizon, max_agents, dt_s: fixed sizes; esdf_shape, esdf_resolution_m, esdf_stride.
    """

    # the Opti parameters: CasADi MX
    x0: Any
    ego_size: Any
    agent_x: Any
    agent_y: Any
    agent_h: Any
    agent_len: Any
    agent_wid: Any
    agent_valid: Any
    speed_limit_mps: Any
    route_centerline: Any
    esdf_coef: Any
    esdf_origin: Any
    horizon: int
    max_agents: int
    dt_s: float
    esdf_shape: tuple[int, int]
    esdf_resolution_m: float
    esdf_stride: int
    route_points: int
    _fn: dict = field(default_factory=dict, repr=False)

    # ------------------------------------------------------------------ ESDF
    def esdf(self, px, py):
        """Spline signed distance at points ``px, py`` ([N, 1] MX, map frame) -> [N, 1] MX."""
        qx = (px - self.esdf_origin[0]) / self.esdf_resolution_m
        qy = (py - self.esdf_origin[1]) / self.esdf_resolution_m
        return cubic_bspline(self.esdf_coef, self.esdf_shape, qx, qy)

    # ------------------------------------------------------------------ values
    def values(self, ctx: PlanningContext, fields=None) -> dict:
        """Numeric values of the parameters for ``ctx`` ({attribute name: array}); ``fields``:
        only these attributes (default all; e.g. a solver whose terms use a few of them)."""
        want = set(fields) if fields is not None else None
        def need(*names):
            return want is None or not want.isdisjoint(names)

        out: dict[str, Any] = {}
        if need("x0"):
            out["x0"] = np.asarray(ctx.ego_state0, np.float64)
        if need("ego_size"):
            out["ego_size"] = np.array([ctx.vehicle.length_m, ctx.vehicle.width_m])
        agent_fields = ("agent_x", "agent_y", "agent_h", "agent_len", "agent_wid", "agent_valid")
        if need(*agent_fields):
            boxes, valid = self._agents(ctx)
            out.update(agent_x=boxes[..., 0].T, agent_y=boxes[..., 1].T,
                       agent_h=boxes[..., 2].T, agent_len=boxes[..., 3].T,
                       agent_wid=boxes[..., 4].T, agent_valid=valid.T.astype(float))
        if need("speed_limit_mps"):
            out["speed_limit_mps"] = float(ctx.speed_limit_mps)
        if need("route_centerline"):
            out["route_centerline"] = _resample(np.asarray(ctx.route_centerline, np.float64),
                                                self.route_points)
        if need("esdf_coef", "esdf_origin"):
            g = ctx.esdf
            coef = np.asarray(g.values, np.float64)[::self.esdf_stride, ::self.esdf_stride]
            if coef.shape != self.esdf_shape or not np.isclose(
                    g.resolution_m * self.esdf_stride, self.esdf_resolution_m):
                raise ValueError(f"CasadiContext.set_values: ESDF grid {coef.shape} at "
                                 f"{g.resolution_m * self.esdf_stride} m differs from the one "
                                 f"the NLP was built for {self.esdf_shape} at "
                                 f"{self.esdf_resolution_m} m")
            out.update(esdf_coef=coef.ravel(order="C"),
                       esdf_origin=np.asarray(g.origin_xy, np.float64))
        return out if want is None else {k: v for k, v in out.items() if k in want}

    def _agents(self, ctx: PlanningContext) -> tuple[np.ndarray, np.ndarray]:
        """Agent boxes [m, T, 5] (invalid ones parked far) and validity [m, T]: the ``m``
        agents that come closest to the ego's start, padded with invalid ones."""
        t, m = self.horizon, self.max_agents
        boxes = np.asarray(ctx.agent_boxes, np.float64)
        valid = np.asarray(ctx.agent_valid, bool)
        if boxes.ndim != 3 or boxes.shape[1] < t:
            raise ValueError(f"CasadiContext.set_values: agent_boxes {boxes.shape} must be "
                             f"[M, >= {t}, 5]")
        boxes, valid = boxes[:, :t], valid[:, :t]
        if boxes.shape[0] > m:  # keep the m agents that come closest to the ego's start
            d = np.hypot(*(boxes[..., :2] - ctx.ego_state0[:2]).transpose(2, 0, 1))
            d = np.where(valid, d, np.inf).min(1)
            keep = np.sort(np.argsort(d, kind="stable")[:m])
            boxes, valid = boxes[keep], valid[keep]
        pad = m - boxes.shape[0]
        far = np.broadcast_to([FAR_M, FAR_M, 0.0, 1.0, 1.0], (pad, t, 5))
        boxes = np.concatenate([boxes, far]) if pad else boxes
        valid = np.concatenate([valid, np.zeros((pad, t), bool)]) if pad else valid
        boxes = np.where(valid[..., None], boxes, [FAR_M, FAR_M, 0.0, 1.0, 1.0])
        return boxes, valid

    def set_values(self, opti, ctx: PlanningContext) -> None:
        """Fill every parameter of ``opti`` from ``ctx`` (call before each solve)."""
        for name, v in self.values(ctx).items():
            opti.set_value(getattr(self, name), v)


@dataclass(frozen=True)
class SymContext:
    """What an xp term reads on CasADi: the :class:`~diffusearch.objectives.TorchContext` fields
    of the same names and shapes, as :class:`~diffusearch.objectives.xp.Sym`, ego-local frame.

    Attributes:
        ego_state0: [4] (x = y = 0); ego_size: [2]; agent_boxes: [M, T, 5];
        agent_valid: [M, T] 0/1; speed_limit_mps: []; route_centerline: [P, 2] (P =
        ``route_points``); dt_s: float.
    """

    ego_state0: Sym
    ego_size: Sym
    agent_boxes: Sym
    agent_valid: Sym
    speed_limit_mps: Sym
    route_centerline: Sym
    dt_s: float


def sym_inputs(ego, cctx: CasadiContext) -> tuple[Sym, SymContext]:
    """An xp term's CasADi inputs: ego ``[T, 4]`` MX (map frame) -> ego Sym ``[1, T, 4]`` and
    the :class:`SymContext`, both shifted so that the ego's current position is the origin."""
    x0 = cctx.x0
    t, m = cctx.horizon, cctx.max_agents
    shift = ca.horzcat(x0[0], x0[1], 0, 0)
    ego_local = Sym.of(ego - ca.repmat(shift, ego.shape[0], 1), (1,) + tuple(ego.shape))
    fields = (cctx.agent_x - x0[0], cctx.agent_y - x0[1], cctx.agent_h, cctx.agent_len,
              cctx.agent_wid)  # each [T, M]
    stacked = ca.vertcat(*[ca.vec(f) for f in fields])  # element (t, m, k) at k T M + m T + t
    mi, ti, ki = np.meshgrid(np.arange(m), np.arange(t), np.arange(5), indexing="ij")
    boxes = Sym(stacked, (5 * t * m,))._take(ki * t * m + mi * t + ti)
    route = cctx.route_centerline - ca.repmat(ca.horzcat(x0[0], x0[1]), cctx.route_points, 1)
    ctx = SymContext(
        ego_state0=Sym(ca.vertcat(0, 0, x0[2], x0[3]), (4,)), ego_size=Sym(cctx.ego_size, (2,)),
        agent_boxes=boxes, agent_valid=Sym.of(cctx.agent_valid.T, (m, t)),
        speed_limit_mps=Sym(cctx.speed_limit_mps, ()), route_centerline=Sym.of(route),
        dt_s=cctx.dt_s)
    return ego_local, ctx


def casadi_context(opti, ctx_like: PlanningContext, *, max_agents: int | None = None,
                   esdf_stride: int = 1, route_points: int = 64) -> CasadiContext:
    """Create the parameters of a :class:`CasadiContext` in ``opti`` (values not set yet).

    Args:
        opti: a ``casadi.Opti``.
        ctx_like: a context whose shapes the NLP is built for (horizon T = its agent horizon).
        max_agents: agents kept (nearest first; default: as many as ``ctx_like`` has, >= 1).
        esdf_stride: keep every n-th ESDF grid value as a spline control point (fewer
            parameters, coarser field).
        route_points: the route polyline is resampled to this many points.
    """
    t = int(np.shape(ctx_like.agent_boxes)[1]) if np.ndim(ctx_like.agent_boxes) == 3 else 80
    m = int(max_agents if max_agents is not None else max(np.shape(ctx_like.agent_boxes)[0], 1))
    h, w = np.asarray(ctx_like.esdf.values)[::esdf_stride, ::esdf_stride].shape
    p = opti.parameter
    return CasadiContext(
        x0=p(4), ego_size=p(2), agent_x=p(t, m), agent_y=p(t, m), agent_h=p(t, m),
        agent_len=p(t, m), agent_wid=p(t, m), agent_valid=p(t, m), speed_limit_mps=p(),
        route_centerline=p(route_points, 2), esdf_coef=p(h * w), esdf_origin=p(2), horizon=t,
        max_agents=m, dt_s=float(ctx_like.dt_s), esdf_shape=(h, w),
        esdf_resolution_m=float(ctx_like.esdf.resolution_m * esdf_stride), esdf_stride=esdf_stride,
        route_points=route_points)


_BASIS = (
    lambda f: (1 - f) ** 3 / 6,
    lambda f: (3 * f**3 - 6 * f**2 + 4) / 6,
    lambda f: (-3 * f**3 + 3 * f**2 + 3 * f + 1) / 6,
    lambda f: f**3 / 6,
)


def cubic_bspline(coef, shape: tuple[int, int], qx, qy):
    """Uniform cubic B-spline with control point ``coef[i * W + j]`` at grid index (x=j, y=i).

    Works for CasADi MX (parametric gather, C2 in the query) and numpy (the test reference).
    ``qx, qy`` are in grid units and clamped to ``[1, n - 2)``.
    """
    h, w = shape
    fmin: Any
    fmax: Any
    floor: Any
    if type(qx).__module__.startswith("casadi"):
        fmin, fmax, floor = ca.fmin, ca.fmax, ca.floor
    else:
        fmin, fmax, floor = np.minimum, np.maximum, np.floor
    qx = fmin(fmax(qx, 1.0), w - 2.0 - 1e-6)
    qy = fmin(fmax(qy, 1.0), h - 2.0 - 1e-6)
    jx, iy = floor(qx), floor(qy)
    fx, fy = qx - jx, qy - iy
    bx = [b(fx) for b in _BASIS]
    by = [b(fy) for b in _BASIS]
    out = 0
    for a in range(4):
        for b in range(4):
            idx = (iy + (b - 1)) * w + (jx + (a - 1))
            g = coef[idx] if not isinstance(coef, np.ndarray) else coef[idx.astype(np.int64)]
            out = out + bx[a] * by[b] * g
    return out


def _resample(line: np.ndarray, n: int) -> np.ndarray:
    """Resample a polyline [P, 2] to n points equally spaced in arc length."""
    arc = np.r_[0.0, np.cumsum(np.hypot(*np.diff(line, axis=0).T))]
    s = np.linspace(0.0, arc[-1], n)
    return np.stack([np.interp(s, arc, line[:, 0]), np.interp(s, arc, line[:, 1])], -1)

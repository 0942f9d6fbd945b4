"""The refiner's optimal-control problem, built once per (objective set, horizon, config).

Decision variables, stage-wise (``w = [z_0, u_0, s_0, z_1, u_1, s_1, ..., z_N]``), in the
*local frame* (the map frame shifted so that the current position is the origin, so metres stay
O(10-100) whatever the map's coordinates):

* node states ``z_j = (x, y, heading, speed, accel, steer, distance)`` of the rear axle,
  j = 0..N (``distance``: the path length so far, which keeps the progress term banded);
* inputs ``u_j = (jerk, steer rate)``: the actions (accel, steer) are states, so every actuator
  and rate limit is a bound;
* slacks ``s_j`` of the stage's soft constraints (comfort; collision and drivable area with
  ``form="slack"``).

Dynamics (multiple shooting, one equality block per interval): over interval j the actions ramp
from ``(accel_j, steer_j)`` at the interval's rates (first-order hold: step i takes
``accel_j + i dt jerk_j``, the same for the steering) through ``substeps`` Euler steps of 0.1 s
of the kinematic bicycle (:func:`dynamics.bicycle_step`, the equations of the numpy/torch
rollout), so the 10 Hz trajectory is exactly the rollout of the returned 10 Hz actions.

Cost, every term per step or per stage (so the exact Hessian is block-banded and cheap), all
divided by its value at the warm start (a parameter: the solver's tolerances are then relative
to the problem at hand):

* collision, at every ``check_every``-th step against the ``agent_slots`` agents nearest to the
  proposal there: the gap ``D`` = distance of the ego's centre to the agent's box grown by the
  ego's extents along the agent's axes (exact when the closest points lie along an axis of the
  agent: following, side by side, crossing at right angles; conservative near its corners),
  smoothed at the box's edges; violation ``r - D``;
* drivable area, at the same steps: the ESDF at the 8 footprint points, linearised at the
  proposal's footprint (``esdf_model="linear"``: affine in the pose) or a cubic B-spline over
  the problem's own grid (``"spline"``: global, but MX-only and slower); violation
  ``sd + margin``;
* both as ``weight / n * Psi'(g * ramp(violation))`` with the shared terms' ``Psi'`` and gain
  ``g``, ``ramp`` a smooth max(., 0) of width ``ramp_m`` and ``n`` the proposal's count of
  violating pairs / steps (>= 1, a frozen normaliser: the shared terms divide by the count), or
  with ``form="slack"`` as ``slack >= violation``, ``slack >= 0``, the penalty on the slack;
* progress: the shared formula on the rear axle's mean speed (its path length is exactly ``dt``
  times the sum of its speeds: the ``distance`` state), with the kinks smoothed;
* comfort: the exceedances ``max(|j| - j_max, 0)`` as slacks (``s >= j - j_max``,
  ``s >= -j - j_max``), penalised as the shared term; the jerk from each stage's node and inputs
  (``comfort_model="inputs"``: longitudinal = the jerk input, lateral = d(v^2 tan(steer) / L)/dt
  of the rear axle) or by the shared formula (``"exact"``: third differences of the centre
  positions, split along the heading);
* every other term of the objective set: its registered CasADi twin
  (:func:`objectives.casadi_cost`, same weight), in the same local frame;
* regularisers towards the proposal: ``proposal_weight`` x mean squared lateral offset from its
  path (along its normal at the same step), ``speed_weight`` x mean squared speed difference,
  ``rate_weight`` x mean squared normalised input rates. (Absolute position tracking would make
  swerving a descent direction whenever the plan runs ahead of or behind the proposal, a
  nonconvexity of the nonholonomic vehicle.)
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np

from diffusearch.dynamics import bicycle_step
from diffusearch.objectives import casadi_context, casadi_cost
from diffusearch.objectives._ops import FOOTPRINT_UNITS, PSI_LINEAR_FROM
from diffusearch.objectives.casadi_context import cubic_bspline
from diffusearch.objectives.progress import band
from diffusearch.refiners.casadi.config import CasadiConfig

NZ, NU = 7, 2  # node state (x, y, heading, speed, accel, steer, distance); jerk, steer rate
OWN_TERMS = ("collision", "drivable", "progress", "comfort")  # structured forms (others: twins)
_NPT = len(FOOTPRINT_UNITS)
_OK = {"Solve_Succeeded", "Solved_To_Acceptable_Level", "SOLVER_RET_SUCCESS"}


@dataclass
class Ocp:
    """A built problem: its solver(s) and how to fill their vectors (internal)."""

    solver: Any
    nlp: dict  # the symbolic problem (for the solver with a deadline, built on first use)
    cfg: CasadiConfig
    n: int  # shooting intervals
    k: int  # 0.1 s steps per interval
    nw: int
    stage_len: int  # entries of w per stage (z, u and slacks)
    slack_items: list  # [(term, slacks per stage)] in the order of a stage's slacks
    checked: np.ndarray  # steps (0-based) where collision and drivable area are evaluated
    p_layout: dict  # parameter name -> (offset, (rows, cols))
    np_: int
    lbg: np.ndarray
    ubg: np.ndarray
    cctx: Any  # objectives.CasadiContext of the twin terms (or None)
    cctx_fields: dict  # {CasadiContext field the twins use: its parameter name}
    own: dict  # {term: (weight, params)} of the structured terms present
    probe: Any  # Function(w, p) -> (collision violations, drivable violations, cost, slacks..)
    expandable: bool
    _deadline: Any = field(default=None, repr=False)  # (solver, iteration callback)

    def z_index(self, j: int) -> int:
        return j * self.stage_len

    def unpack(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Node states [N+1, 7] and inputs [N, 2] of a solution vector."""
        w = np.asarray(w, np.float64).ravel()
        s = self.stage_len
        z = np.stack([w[j * s:j * s + NZ] for j in range(self.n + 1)])
        u = np.stack([w[j * s + NZ:j * s + NZ + NU] for j in range(self.n)])
        return z, u

    def deadline_solver(self):
        """(solver, callback): the same problem with an iteration callback that stops at
        ``callback.deadline`` (a ``time.perf_counter()`` value); built on first use, since the
        callback costs every iteration a little."""
        if self._deadline is None:
            stop = _deadline_stop(self.nw, self.lbg.size, self.np_)
            self._deadline = (_make_solver(self.nlp, self.cfg, self.expandable, stop,
                                           _equality(self.lbg, self.ubg)), stop)
        return self._deadline


class _Params:
    """Collects named MX parameters into one vector (the layout fills it)."""

    def __init__(self):
        self._ca, self.syms, self.layout, self.size = ca, [], {}, 0

    def parameter(self, rows: int = 1, cols: int = 1, name: str | None = None):
        name = name or f"p{len(self.syms)}"
        s = self._ca.MX.sym(name, rows, cols)
        self.syms.append(s)
        self.layout[name] = (self.size, (rows, cols))
        self.size += rows * cols
        return s


class _CctxFactory:
    """``opti``-like factory for :func:`objectives.casadi_context` (MX parameters)."""

    def __init__(self, params: _Params):
        self.params, self.count = params, 0

    def parameter(self, rows: int = 1, cols: int = 1):
        self.count += 1
        return self.params.parameter(rows, cols, f"cctx{self.count}")


# ----------------------------------------------------------------------------- smooth pieces
def psi1(x):
    """Psi(x) - 1 = e^x - x - 1 for x >= 0, linear beyond PSI_LINEAR_FROM (as the shared terms)."""
    xm = PSI_LINEAR_FROM
    xc = ca.fmin(x, xm)
    return ca.expm1(xc) - xc + float(np.expm1(xm)) * ca.fmax(x - xm, 0.0)


def ramp(v, width: float):
    """A C-infinity max(v, 0): ``(v + sqrt(v^2 + width^2)) / 2`` (``width / 2`` at 0,
    ``~width^2 / (4 |v|)`` far below)."""
    return 0.5 * (v + ca.sqrt(v * v + width * width))


def _smooth_max2(a, b, width: float):
    """A C-infinity max(a, b) (the construction of :func:`ramp`)."""
    return 0.5 * (a + b + ca.sqrt((a - b) ** 2 + width * width))


def point_box_distance(px, py, cx, cy, c, s, hl, hw, width: float):
    """Signed distance of points to boxes (centre, heading cos/sin, half sizes), broadcast,
    C-infinity: smoothed at the box's edges and axes by ``width`` [m]."""
    dx, dy = px - cx, py - cy
    u = ca.sqrt((dx * c + dy * s) ** 2 + width * width)  # |coordinates| in the box's frame
    v = ca.sqrt((-dx * s + dy * c) ** 2 + width * width)
    qx, qy = u - hl, v - hw
    rx, ry = ramp(qx, width), ramp(qy, width)
    return ca.sqrt(rx * rx + ry * ry) - ramp(-_smooth_max2(qx, qy, width), width)


def minkowski_gap(ego, agent, width: float):
    """Gap between the ego's and the agents' boxes (rows broadcast): the distance of the ego's
    centre to the agent's box grown by the ego's extents along the agent's axes, i.e. the
    bounding box (in the agent's frame) of the two boxes' Minkowski sum. ``ego`` = (x, y, cos,
    sin, half length, half width), ``agent`` the same."""
    ex, ey, ec, es, el, ew = ego
    ax, ay, ac, as_, al, aw = agent
    cos_r = ca.sqrt((ec * ac + es * as_) ** 2 + 1e-4)  # |cos|, |sin| of the relative heading
    sin_r = ca.sqrt((es * ac - ec * as_) ** 2 + 1e-4)
    return point_box_distance(ex, ey, ax, ay, ac, as_, al + el * cos_r + ew * sin_r,
                              aw + el * sin_r + ew * cos_r, width)


def esdf_points(cfg: CasadiConfig) -> int:
    """Points per side of the problem's own ESDF grid (``esdf_model="spline"``, twins)."""
    return round(cfg.esdf_size_m / cfg.esdf_resolution_m) + 1


def checked_steps(cfg: CasadiConfig, horizon: int) -> np.ndarray:
    """Steps (0-based) where collision and drivable area are evaluated (ending at step T)."""
    return np.arange(cfg.check_every - 1, horizon, cfg.check_every)


def _rep(e, m: int):
    """[T, 1] -> [T * m, 1], each row repeated m times (row t * m + i)."""
    return ca.reshape(ca.repmat(e, 1, m).T, -1, 1)


# ----------------------------------------------------------------------------- the problem
def build(objectives, horizon: int, cfg: CasadiConfig, template_ctx) -> Ocp:
    """Build the problem and its solver (vehicle, world and proposal are parameters)."""
    k, dt = cfg.substeps, 0.1
    n, h, t_steps, slots = horizon // k, cfg.nlp_dt_s, horizon, cfg.agent_slots
    own = {name: (objectives.weights[name], objectives.params[name]) for name in OWN_TERMS
           if name in objectives.names and objectives.weights[name] > 0}
    checked = checked_steps(cfg, horizon)
    t_chk = len(checked)
    slack_items = []  # slacks per stage, in order
    if cfg.form == "slack":  # one checked step per stage (validated): its pairs and points
        slack_items += [(nm, per) for nm, per in (("collision", slots), ("drivable", _NPT))
                        if nm in own]
    if "comfort" in own:  # longitudinal and lateral exceedance, per stage or per step
        slack_items.append(("comfort", 2 * k if cfg.comfort_model == "exact" else 2))
    ns = sum(per for _, per in slack_items)

    par = _Params()
    p_veh = par.parameter(4, 1, "vehicle")  # wheelbase, rear axle to centre, length, width
    p_prop = par.parameter(t_steps, 5, "proposal")  # x, y (local frame), normal, speed
    p_norm = par.parameter(2, 1, "normalisers")  # collision pairs, drivable steps (>= 1)
    p_scale = par.parameter(1, 1, "scale")  # the objective is divided by this
    p_road = par.parameter(2, 1, "road")  # current speed, speed limit [m/s]
    p_x0 = par.parameter(3, 1, "start")  # current centre x, y (local frame), heading
    if "collision" in own:
        p_agents = par.parameter(t_chk * slots, 6, "agents")  # x, y, cos, sin, half l, half w
    n_grid = esdf_points(cfg)
    if "drivable" in own and cfg.esdf_model == "spline":  # B-spline control points, frame
        p_grid = par.parameter(n_grid * n_grid, 1, "esdf_grid")
        p_frame = par.parameter(3, 1, "esdf_frame")  # origin x, y (local frame), cell
    elif "drivable" in own:  # affine in the pose per footprint point (world.esdf_models)
        p_esdf = par.parameter(t_chk * _NPT, 5, "esdf")
    wb, off, length, width = (p_veh[i] for i in range(4))

    zs = [ca.MX.sym(f"z{j}", NZ) for j in range(n + 1)]
    us = [ca.MX.sym(f"u{j}", NU) for j in range(n)]
    ss = [ca.MX.sym(f"s{j}", ns) for j in range(n)]
    w = ca.vertcat(*[e for j in range(n) for e in (zs[j], us[j]) + ((ss[j],) if ns else ())],
                   zs[n])

    # dynamics and the 10 Hz rear-axle states
    dyn, rear = [], []
    for j in range(n):
        x, y, psi, v, a, d, dist = ca.vertsplit(zs[j])
        for i in range(k):
            dist = dist + v * dt  # the rear axle's path length (exact for the Euler step)
            x, y, psi, v = bicycle_step(x, y, psi, v, a + i * dt * us[j][0],
                                        d + i * dt * us[j][1], wb, dt, clamp_speed=False)
            # where the step is a node, the terms read the node's variables (equal by the
            # dynamics constraint): per-step terms then depend on few variables each, which
            # keeps their second derivatives cheap
            rear.append(tuple(zs[j + 1][c] for c in range(4)) if i == k - 1 else (x, y, psi, v))
        dyn.append(zs[j + 1] - ca.vertcat(x, y, psi, v, a + h * us[j][0], d + h * us[j][1],
                                          dist))  # x_{k+1} - F(x_k, u_k): fatrop's form
    rx, ry, rpsi, rv = (ca.vertcat(*[r[c] for r in rear]) for c in range(4))
    cos_p, sin_p = ca.cos(rpsi), ca.sin(rpsi)
    cx, cy = rx + off * cos_p, ry + off * sin_p
    ego = ca.horzcat(cx, cy, rpsi, rv)  # [T, 4] centre states, local frame

    cost: Any = 0  # then CasADi MX
    slacked = {}  # term -> (violations that its slacks bound from above, penalty of the slacks)
    viol_coll = viol_drv = ca.MX(0, 1)
    ccx, ccy, ccos, csin = (ca.vertcat(*[e[t] for t in checked]) for e in (cx, cy, cos_p, sin_p))
    soft = []  # (term, violations [T_c * rows], weight / n, gain)
    if "collision" in own:
        wgt, prm = own["collision"]
        box = (_rep(ccx, slots), _rep(ccy, slots), _rep(ccos, slots), _rep(csin, slots),
               0.5 * length, 0.5 * width)
        viol_coll = prm.radius_m - minkowski_gap(box, [p_agents[:, i] for i in range(6)],
                                                 cfg.ramp_m)
        soft.append(("collision", viol_coll, wgt / p_norm[0], prm.gain / prm.radius_m))
    if "drivable" in own:
        wgt, prm = own["drivable"]
        if cfg.esdf_model == "spline":
            ul = np.tile(FOOTPRINT_UNITS[:, 0], t_chk)[:, None]
            uw = np.tile(FOOTPRINT_UNITS[:, 1], t_chk)[:, None]
            c8, s8 = _rep(ccos, _NPT), _rep(csin, _NPT)
            px = _rep(ccx, _NPT) + ul * length * c8 - uw * width * s8
            py = _rep(ccy, _NPT) + ul * length * s8 + uw * width * c8
            sd = cubic_bspline(p_grid, (n_grid, n_grid), (px - p_frame[0]) / p_frame[2],
                               (py - p_frame[1]) / p_frame[2])
        else:
            sd = (p_esdf[:, 0] + p_esdf[:, 1] * _rep(ccx, _NPT) + p_esdf[:, 2] * _rep(ccy, _NPT)
                  + p_esdf[:, 3] * _rep(ccos, _NPT) + p_esdf[:, 4] * _rep(csin, _NPT))
        viol_drv = sd + prm.margin_m
        soft.append(("drivable", viol_drv, wgt / p_norm[1], prm.gain))
    for name, viol, scale, gain in soft:
        if cfg.form == "slack":
            slacked[name] = ([viol], lambda sl, sc=scale, g=gain: sc * ca.sum1(psi1(g * sl)))
        else:
            cost += scale * ca.sum1(psi1(gain * ramp(viol, cfg.ramp_m)))

    if "progress" in own:
        wgt, prm = own["progress"]
        lo, hi = band(p_road[1], prm)
        vbar = zs[n][6] / (t_steps * dt)  # mean speed
        dev = ca.sqrt((vbar - 0.5 * (lo + hi)) ** 2 + 1e-4) - 0.5 * (hi - lo)
        cost += wgt * ramp(dev, cfg.ramp_speed_mps) ** 2
    if "comfort" in own:
        wgt, prm = own["comfort"]
        if cfg.comfort_model == "inputs":  # per stage, from its node and inputs
            za, ua = ca.horzcat(*zs[:n]).T, ca.horzcat(*us).T  # [N, 7], [N, 2]
            tan_d = ca.tan(za[:, 5])
            j_lat = (2 * za[:, 3] * za[:, 4] * tan_d
                     + za[:, 3] ** 2 * (1 + tan_d**2) * ua[:, 1]) / wb
            both, steps_per = ca.reshape(ca.horzcat(ua[:, 0], j_lat).T, -1, 1), k
            count = n
        else:  # the shared formula; jerk m goes to stage m // k (spare slacks held at 0)
            xy = ca.vertcat(ca.horzcat(p_x0[0], p_x0[1]), ca.horzcat(cx, cy))  # [T+1, 2]
            head = ca.vertcat(p_x0[2], rpsi)[2:-1]
            jerk = (xy[3:, :] - 3 * xy[2:-1, :] + 3 * xy[1:-2, :] - xy[:-3, :]) / dt**3
            j_lon = jerk[:, 0] * ca.cos(head) + jerk[:, 1] * ca.sin(head)
            j_lat = -jerk[:, 0] * ca.sin(head) + jerk[:, 1] * ca.cos(head)
            spare = n * k - (t_steps - 2)
            both = ca.vertcat(ca.reshape(ca.horzcat(j_lon, j_lat).T, -1, 1),
                              ca.MX.zeros(2 * spare, 1))
            steps_per, count = 1, n * k
        lim = np.tile([prm.j_lon_max_mps3, prm.j_lat_max_mps3], count)[:, None]
        if cfg.comfort_model == "exact":
            lim[2 * (t_steps - 2):] = 0.0
        slacked["comfort"] = ([both - lim, -both - lim],
                              lambda sl, w_=wgt, m=steps_per: (w_ * 0.5 * m * ca.sumsqr(sl)
                                                               / (t_steps - 2)))

    # stage-wise order (fatrop's structure): interval j's dynamics, then its slack rows
    lbg: Any  # lists of rows, then their arrays
    ubg: Any
    g, lbg, ubg = [], [], []
    slack_init = [ca.fmax(*slacked[nm][0]) if len(slacked[nm][0]) == 2 else slacked[nm][0][0]
                  for nm, _ in slack_items]
    for j in range(n):
        g.append(dyn[j])
        lbg.append(np.zeros(NZ))
        ubg.append(np.zeros(NZ))
        col = 0
        for name, per in slack_items:
            viols, penalty = slacked[name]
            sl = ss[j][col:col + per]
            for viol in viols:
                g.append(sl - viol[j * per:(j + 1) * per])
                lbg.append(np.zeros(per))
                ubg.append(np.full(per, np.inf))
            cost += penalty(sl)
            col += per

    cctx, cctx_fields = None, {}
    rest = [s for s in objectives.names if s not in own and objectives.weights[s] > 0]
    if rest:
        cctx = casadi_context(_CctxFactory(par), template_ctx,
                              max_agents=template_ctx.agent_boxes.shape[0])
        twin_cost = casadi_cost(objectives.only(*rest), ego, cctx)
        cctx_fields = {f.name: getattr(cctx, f.name).name() for f in dataclasses.fields(cctx)
                       if isinstance(getattr(cctx, f.name), ca.MX)
                       and ca.depends_on(twin_cost, getattr(cctx, f.name))}
        cost += twin_cost

    du = ca.vertcat(*[ca.vertcat(u[0] / cfg.max_jerk_mps3, u[1]) for u in us])
    cost += cfg.rate_weight * ca.sumsqr(du) / n
    e_lat = (cx - p_prop[:, 0]) * p_prop[:, 2] + (cy - p_prop[:, 1]) * p_prop[:, 3]
    cost += cfg.proposal_weight * ca.sumsqr(e_lat) / t_steps
    cost += cfg.speed_weight * ca.sumsqr(rv - p_prop[:, 4]) / t_steps

    p = ca.vertcat(*[ca.vec(s) for s in par.syms])
    gvec = ca.vertcat(*g)
    lbg, ubg = np.concatenate(lbg), np.concatenate(ubg)
    expandable = _expandable(w, p, cost, gvec)
    nlp = {"x": w, "p": p, "f": cost / p_scale, "g": gvec}
    probe = ca.Function("probe", [w, p], [viol_coll, viol_drv, cost] + slack_init)
    probe = probe.expand() if expandable else probe
    return Ocp(solver=_make_solver(nlp, cfg, expandable, None, _equality(lbg, ubg)), nlp=nlp,
               cfg=cfg, n=n, k=k, nw=w.numel(), stage_len=NZ + NU + ns,
               slack_items=slack_items, checked=checked, p_layout=par.layout, np_=par.size,
               lbg=lbg, ubg=ubg, cctx=cctx, cctx_fields=cctx_fields, own=own, probe=probe,
               expandable=expandable)


def _equality(lbg, ubg) -> list[bool]:
    return [bool(e) for e in (np.asarray(lbg) == np.asarray(ubg))]


def _expandable(w, p, f, g) -> bool:
    """Whether the whole problem has SX twins (expand=True: fast evaluation)."""
    try:
        ca.Function("probe", [w, p], [f, g]).expand()
        return True
    except RuntimeError:
        return False


def _make_solver(nlp, cfg: CasadiConfig, expand: bool, stop, equality):
    """The configured solver; ``stop``: an iteration callback (or None)."""
    common: dict[str, Any] = {"expand": expand, "print_time": False}
    if stop is not None:
        common["iteration_callback"] = stop
    if cfg.jit:
        common.update(jit=True, compiler="shell", jit_options={"flags": ["-O1"]})
    if cfg.solver == "ipopt":
        opts = {"print_level": 0, "sb": "yes", "max_iter": cfg.max_iter, "tol": cfg.tol,
                "acceptable_tol": cfg.acceptable_tol, "acceptable_iter": cfg.acceptable_iter,
                "hessian_approximation": cfg.hessian, "mu_strategy": "monotone",
                "mu_init": cfg.mu_init, "barrier_tol_factor": 100.0, **dict(cfg.solver_options)}
        return ca.nlpsol("casadi_refiner", "ipopt", nlp, {**common, "ipopt": opts})
    if cfg.solver == "fatrop":
        common.pop("iteration_callback", None)
        opts = {"structure_detection": "auto", "equality": equality,
                "fatrop": {"max_iter": cfg.max_iter, "tol": cfg.tol, "mu_init": cfg.mu_init,
                           "acceptable_tol": cfg.acceptable_tol,
                           "acceptable_iter": cfg.acceptable_iter, "print_level": 0,
                           **dict(cfg.solver_options)}}
        return ca.nlpsol("casadi_refiner", "fatrop", nlp, {**common, **opts})
    opts = {"max_iter": cfg.max_iter, "tol_pr": cfg.tol, "tol_du": cfg.tol,
            "hessian_approximation": cfg.hessian, "qpsol": "qrqp",
            "qpsol_options": {"print_iter": False, "print_header": False, "error_on_fail": False},
            "print_iteration": False, "print_header": False, "print_status": False,
            "convexify_strategy": "regularize", "error_on_fail": False}
    return ca.nlpsol("casadi_refiner", "sqpmethod", nlp, {**common, **opts})


def _deadline_stop(nx: int, ng: int, np_: int):
    """An iteration callback that returns 1 (= stop) once ``.deadline`` (perf_counter) passed."""
    class DeadlineStop(ca.Callback):
        def __init__(self):
            ca.Callback.__init__(self)
            self.sizes = {"x": nx, "lam_x": nx, "g": ng, "lam_g": ng, "p": np_, "lam_p": np_,
                          "f": 1}
            self.deadline = np.inf
            self.construct("deadline_stop", {})

        def get_n_in(self):
            return ca.nlpsol_n_out()

        def get_n_out(self):
            return 1

        def get_name_in(self, i):
            return ca.nlpsol_out(i)

        def get_name_out(self, i):
            return "stop"

        def get_sparsity_in(self, i):
            m = self.sizes.get(ca.nlpsol_out(i), 0)
            return ca.Sparsity.dense(m) if m else ca.Sparsity(0, 0)

        def eval(self, arg):
            return [1 if time.perf_counter() > self.deadline else 0]

    return DeadlineStop()

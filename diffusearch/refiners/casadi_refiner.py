"""CasADi/IPOPT trajectory refiner: the shared objectives as a nonlinear program.

The NLP is built once per (objective set, horizon) and solved per call (STYLE.md, principle 9):

1. Decision variables (multiple shooting on a coarse grid, ``nlp_dt_s`` = ``substeps`` x 0.1 s):
   rear-axle node states ``X [4, N+1]`` (x, y, heading, speed) and held controls
   ``U [2, N]`` (acceleration [m/s^2], steering [rad]), ``N = T / substeps``.
2. Dynamics: inside every shooting interval the kinematic bicycle (:func:`dynamics.bicycle_step`,
   the same equations as the numpy/torch rollout) takes ``substeps`` Euler steps of 0.1 s with the
   interval's control held, so the 10 Hz trajectory the objectives see is *exactly* the bicycle
   rollout of the piecewise-constant controls (no resampling error). Node continuity
   ``X[:, j+1] = F(X[:, j], U[:, j])`` is an equality constraint.
3. Bounds: speed in [0, v_max]; acceleration in [-max_decel, max_accel]; |steering| <= max_steer;
   rate bounds between consecutive controls: |jerk| <= ``max_jerk_mps3``, |steer rate| <=
   ``VehicleParams.max_steer_rate_radps``.
4. Cost: ``objectives.casadi_cost(objs, ego [T, 4], cctx)`` (same terms and weights as guidance and
   MCTS) + the regulariser ``proposal_weight * mean_t |p_t - p_t^proposal|^2`` [1/m^2] that keeps
   the problem well-posed where the objectives are flat (documented in docs/CONSISTENCY.md).
5. Warm start from the proposal (controls recovered by :func:`dynamics.actions_from_trajectory`);
   IPOPT with ``max_iter``, a wall-time limit and an iteration callback that stops at
   ``Budget.deadline_s`` (less a running estimate of one iteration and the final scoring).

After the solve the controls are rolled out again with :func:`dynamics.rollout` (so the returned
trajectory is dynamically exact) and compared with the proposal on the numpy objective
(:func:`objectives.mcts_reward`): the refiner never returns something worse than its input. On a
solver failure (infeasible, iteration or time limit, exception) it returns the better of the last
iterate and the proposal with ``info["failed"] = True`` and a message; it never raises into the
planning loop (only malformed inputs raise ``ValueError``).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from diffusearch.dynamics import actions_from_trajectory, bicycle_step, rollout
from diffusearch.types import Budget, PlanningContext, Prediction, Refinement

__all__ = ["CasadiConfig", "CasadiRefiner"]

_VEHICLE_FIELDS = ("wheelbase_m", "rear_axle_to_center_m", "max_accel_mps2", "max_decel_mps2",
                   "max_steer_rad", "max_steer_rate_radps", "max_speed_mps")


@dataclass(frozen=True, slots=True)
class CasadiConfig:
    """Configuration of :class:`CasadiRefiner` (validated in the constructor).

    Attributes:
        horizon_steps: T, 10 Hz steps of the trajectory (must match the proposal's).
        substeps: 0.1 s Euler steps per shooting interval (nlp_dt_s = 0.1 * substeps).
        max_agents: agents in the NLP (nearest to the proposal; fewer are padded as invalid).
        esdf_size_m, esdf_resolution_m: the NLP's own ESDF grid (the context's grid is
            resampled onto it, same centre), so that one NLP serves every context up to that
            side; a larger context grid (a motorway plan) gets an NLP whose grid is 2 or 4 times
            as large and as coarse (same point count), built once. The numpy objective that
            accepts the result uses the context's full grid.
        min_improvement: the solution replaces the proposal only if it lowers the numpy
            objective by more than this fraction (and 1e-9 absolute): no change for no gain.
        max_jerk_mps3: bound on |da/dt| between consecutive controls [m/s^3].
        proposal_weight: weight of the mean squared distance to the proposal [1/m^2].
        max_iter: IPOPT iteration limit.
        max_wall_time_s: IPOPT wall-time limit [s], or None (default): the result then
            depends on the iteration limit only, not on the machine's load; a
            ``Budget.deadline_s`` still stops the solve (iteration callback).
        tol: IPOPT convergence tolerance.
        acceptable_iter: IPOPT 'acceptable' iterations before an early stop.
    """

    horizon_steps: int = 80
    substeps: int = 2
    max_agents: int = 10
    esdf_size_m: float = 120.0
    esdf_resolution_m: float = 1.0
    min_improvement: float = 1e-6
    max_jerk_mps3: float = 8.0
    proposal_weight: float = 1e-4
    max_iter: int = 80
    max_wall_time_s: float | None = None
    tol: float = 1e-4
    acceptable_iter: int = 5

    @property
    def nlp_dt_s(self) -> float:
        """Length of one shooting interval [s]."""
        return 0.1 * self.substeps

    def validate(self) -> None:
        """Raise ValueError naming the field if a value is out of range."""
        if self.substeps < 1 or self.horizon_steps < 1 or self.horizon_steps % self.substeps:
            raise ValueError(f"CasadiConfig: horizon_steps={self.horizon_steps} must be a positive "
                             f"multiple of substeps={self.substeps}")
        if self.max_agents < 1:
            raise ValueError(f"CasadiConfig.max_agents must be >= 1, got {self.max_agents}")
        if self.max_wall_time_s is not None and not self.max_wall_time_s > 0:
            raise ValueError(f"CasadiConfig.max_wall_time_s must be > 0 or None, "
                             f"got {self.max_wall_time_s}")
        for name in ("max_jerk_mps3", "tol", "esdf_resolution_m", "esdf_size_m"):
            if not getattr(self, name) > 0:
                raise ValueError(f"CasadiConfig.{name} must be > 0, got {getattr(self, name)}")
        if self.proposal_weight < 0 or self.max_iter < 1:
            raise ValueError("CasadiConfig: proposal_weight must be >= 0 and max_iter >= 1")


@dataclass
class _Nlp:
    """One built NLP: the Opti stack and its symbols (internal; built once, solved many times)."""

    opti: Any
    x: Any  # MX [4, N+1] rear-axle node states
    u: Any  # MX [2, N] held controls
    p_state0: Any  # MX [4] current centre state
    p_proposal: Any  # MX [T, 2] proposal centre positions
    cctx: Any  # objectives.CasadiContext
    p_vehicle: Any  # MX [7] the _VEHICLE_FIELDS of the ego
    stop: Any  # _DeadlineStop: IPOPT iteration callback that ends the solve at a deadline
    agents: int
    expandable: bool  # the whole graph has SX twins: expand=True and an exact Hessian


class CasadiRefiner:
    """Refine a proposal by solving the shared objectives as an NLP (see the module docstring).

    Args:
        config: a :class:`CasadiConfig`; keyword arguments override its fields
            (``get_refiner("casadi", substeps=1)``).
        objectives: objective set to build the NLP for eagerly (default
            ``ObjectiveSet.default()``); other sets passed to :meth:`refine` are built on first
            use and cached. The vehicle, agents and ESDF are NLP parameters, so one NLP
            serves every scene.
    """

    Config = CasadiConfig
    name = "casadi"

    def __init__(self, config: CasadiConfig | None = None, objectives=None, **overrides):
        cfg = config or CasadiConfig()
        if overrides:
            unknown = set(overrides) - {f.name for f in dataclasses.fields(CasadiConfig)}
            if unknown:
                raise ValueError(f"CasadiRefiner: unknown config fields {sorted(unknown)}")
            cfg = dataclasses.replace(cfg, **overrides)
        cfg.validate()
        self.config = cfg
        self._nlps: dict[tuple, _Nlp] = {}
        # running estimates [s] for the deadline: one IPOPT iteration, the final scoring
        self._iter_s, self._finish_s = _Ema(0.02), _Ema(0.03)
        from diffusearch.objectives import ObjectiveSet

        self._get_nlp(objectives or ObjectiveSet.default(), cfg.horizon_steps)

    # ------------------------------------------------------------------ build (once per key)
    def _get_nlp(self, objectives, horizon: int, cfg: CasadiConfig | None = None) -> _Nlp:
        """The NLP for this objective set, horizon and ESDF grid (``cfg``, default the
        refiner's; vehicle, agents and ESDF values are parameters)."""
        cfg = cfg or self.config
        key = (_objectives_key(objectives), horizon, cfg.esdf_size_m, cfg.esdf_resolution_m)
        if key not in self._nlps:
            if len(self._nlps) >= 6:  # bound the cache (each NLP holds its own solver)
                self._nlps.pop(next(iter(self._nlps)))
            self._nlps[key] = _build_nlp(objectives, horizon, cfg)
        return self._nlps[key]

    # ------------------------------------------------------------------ solve (every call)
    def refine(self, prediction: Prediction, context: PlanningContext, objectives,
               budget: Budget = Budget()) -> Refinement:
        """Solve the NLP warm-started from ``prediction.ego``.

        Args:
            prediction: the proposal (ego [T, 4]; agents are taken from ``context``).
            context: planning context (agent boxes [M, T, 5], ESDF, route, ...).
            objectives: the ObjectiveSet whose CasADi terms make the cost.
            budget: ``deadline_s`` stops IPOPT early (iteration callback); ``simulations``
                is not used.
        Returns:
            Refinement with trajectory [T, 4], actions [T, 2] and info keys ``reward``,
            ``breakdown``, ``time_s``, ``failed``, ``message``, ``status``, ``iterations``,
            ``kept_proposal``.
        """
        t_start = time.perf_counter()
        proposal = np.asarray(prediction.ego, np.float64)
        state0 = np.asarray(context.ego_state0, np.float64)
        if proposal.ndim != 2 or proposal.shape[1] != 4 or not np.all(np.isfinite(proposal)):
            raise ValueError(f"CasadiRefiner: prediction.ego must be a finite [T, 4] array, "
                             f"got shape {proposal.shape}")
        if state0.shape != (4,) or not np.all(np.isfinite(state0)):
            raise ValueError("CasadiRefiner: context.ego_state0 must be a finite [4] array")
        vehicle, scorer = context.vehicle, None
        try:
            _check_agents(context, proposal.shape[0])
            scorer = _Scorer(objectives, context)
            if scorer.costs(proposal[None])[0] <= 1e-12:  # nothing to improve: skip the solve
                return _refinement(proposal.copy(), _proposal_actions(proposal, state0, vehicle),
                                   scorer, t_start, failed=False, status="skipped",
                                   message="proposal has objective 0: nothing to refine",
                                   iterations=0, kept_proposal=True, cost=0.0)
            cfg = _grid_config(self.config, context)
            nlp = self._get_nlp(objectives, proposal.shape[0], cfg)
            stop_at = np.inf
            if budget is not None and budget.deadline_s is not None:
                # stop IPOPT early enough for one more iteration and the final scoring
                stop_at = (t_start + budget.deadline_s - self._iter_s.value
                           - self._finish_s.value)
            result = _solve(nlp, state0, proposal, context, cfg, stop_at)
            if result.iterations > 0:
                self._iter_s.update(result.solve_s / result.iterations)
        except Exception as exc:  # noqa: BLE001 -- never raise into the planning loop
            return _fallback(proposal, state0, vehicle, scorer, t_start,
                             f"CasadiRefiner failed before/while solving: {exc!r}")
        t_finish = time.perf_counter()
        try:
            out = _finish(result, proposal, state0, vehicle, scorer, t_start, self.config)
        except Exception as exc:  # noqa: BLE001
            return _fallback(proposal, state0, vehicle, scorer, t_start,
                             f"CasadiRefiner failed after solving ({result.status}): {exc!r}")
        self._finish_s.update(time.perf_counter() - t_finish)
        return out


# ----------------------------------------------------------------------------- NLP building
def _build_nlp(objectives, horizon: int, cfg: CasadiConfig) -> _Nlp:
    """Build the Opti stack (variables, parameters, dynamics, bounds, cost) once."""
    import casadi as ca

    from diffusearch.objectives import casadi_context, casadi_cost

    k, n, dt = cfg.substeps, horizon // cfg.substeps, 0.1
    opti = ca.Opti()
    x, u = opti.variable(4, n + 1), opti.variable(2, n)
    p_state0, p_prop = opti.parameter(4), opti.parameter(horizon, 2)
    p_veh = opti.parameter(len(_VEHICLE_FIELDS))  # the vehicle is a parameter too
    veh = dict(zip(_VEHICLE_FIELDS, ca.vertsplit(p_veh)))
    off, wb = veh["rear_axle_to_center_m"], veh["wheelbase_m"]
    cctx = casadi_context(opti, _template_context(horizon, cfg), max_agents=cfg.max_agents)

    # initial node = current state converted to the rear axle
    opti.subject_to(x[0, 0] == p_state0[0] - off * ca.cos(p_state0[2]))
    opti.subject_to(x[1, 0] == p_state0[1] - off * ca.sin(p_state0[2]))
    opti.subject_to(x[2, 0] == p_state0[2])
    opti.subject_to(x[3, 0] == p_state0[3])
    # multiple shooting: all intervals at once (row vectors [1, N]), `k` Euler substeps each
    sx, sy, spsi, sv = x[0, :n], x[1, :n], x[2, :n], x[3, :n]
    sub_states = []
    for _ in range(k):  # sequential axis: the substeps of one interval
        sx, sy, spsi, sv = bicycle_step(sx, sy, spsi, sv, u[0, :], u[1, :], wb, dt,
                                        clamp_speed=False)
        sub_states.append((sx, sy, spsi, sv))
    opti.subject_to(ca.vertcat(sx, sy, spsi, sv) == x[:, 1:])
    # 10 Hz rear-axle trajectory [T, 4]: step j*k + i + 1 is substep i of interval j;
    # the last substep of each interval is the (constrained-equal) next node variable
    cols = []
    for c in range(4):
        rows = [s[c] for s in sub_states[:-1]] + [x[c, 1:]]
        cols.append(ca.reshape(ca.vertcat(*rows), horizon, 1))  # interleave column-major
    rear = ca.horzcat(*cols)
    ego = ca.horzcat(rear[:, 0] + off * ca.cos(rear[:, 2]), rear[:, 1] + off * ca.sin(rear[:, 2]),
                     rear[:, 2], rear[:, 3])

    # bounds: physical and rate limits
    opti.subject_to(opti.bounded(0.0, x[3, :], veh["max_speed_mps"]))
    opti.subject_to(opti.bounded(-veh["max_decel_mps2"], u[0, :], veh["max_accel_mps2"]))
    opti.subject_to(opti.bounded(-veh["max_steer_rad"], u[1, :], veh["max_steer_rad"]))
    if n > 1:
        h = cfg.nlp_dt_s
        opti.subject_to(opti.bounded(-cfg.max_jerk_mps3 * h, ca.diff(u[0, :], 1, 1),
                                     cfg.max_jerk_mps3 * h))
        rate = veh["max_steer_rate_radps"] * h
        opti.subject_to(opti.bounded(-rate, ca.diff(u[1, :], 1, 1), rate))

    # cost: the shared objectives + the documented regulariser towards the proposal
    reg = cfg.proposal_weight * ca.sumsqr(ego[:, :2] - p_prop) / horizon
    opti.minimize(casadi_cost(objectives, ego, cctx) + reg)
    stop = _DeadlineStop(opti.nx, opti.ng, opti.np)
    expand = _expandable(opti)
    ipopt = {"print_level": 0, "sb": "yes", "max_iter": cfg.max_iter, "tol": cfg.tol,
             "acceptable_tol": 10 * cfg.tol, "acceptable_iter": cfg.acceptable_iter,
             "mu_strategy": "adaptive", "hessian_approximation": "limited-memory"}
    if cfg.max_wall_time_s is not None:
        ipopt["max_wall_time"] = cfg.max_wall_time_s
    opti.solver("ipopt", {"expand": expand, "print_time": False, "iteration_callback": stop},
                ipopt)
    nlp = _Nlp(opti=opti, x=x, u=u, p_state0=p_state0, p_proposal=p_prop, p_vehicle=p_veh,
               cctx=cctx, stop=stop, agents=cfg.max_agents, expandable=expand)
    _warm_up(nlp, cfg, horizon)
    return nlp


def _warm_up(nlp: _Nlp, cfg: CasadiConfig, horizon: int) -> None:
    """Solve once on an empty template world: CasADi builds its derivative functions on the
    first solve, which belongs to construction, not to the first planning call."""
    ctx = _template_context(horizon, cfg)
    t = 0.1 * np.arange(1, horizon + 1)
    proposal = np.stack([5.0 * t, 0 * t, 0 * t, np.full_like(t, 5.0)], -1)
    ctx = dataclasses.replace(ctx, ego_state0=np.array([0.0, 0.0, 0.0, 5.0]))
    try:
        _solve(nlp, ctx.ego_state0, proposal, ctx, cfg, np.inf)
    except Exception:  # noqa: BLE001 -- a failed warm-up only costs time later
        pass


def _expandable(opti) -> bool:
    """Whether the NLP's cost and constraints can be expanded to SX (fast IPOPT callbacks).

    Some terms (e.g. a parametric b-spline ESDF) have no SX evaluation; the NLP then runs on MX
    with a limited-memory Hessian (slower per iteration, see docs/CONSISTENCY.md).
    """
    import casadi as ca

    try:
        ca.Function("probe", [opti.x, opti.p], [opti.f, opti.g]).expand()
        return True
    except RuntimeError:
        return False


class _Ema:
    """Exponential moving average of a duration [s] (for the deadline reserve)."""

    def __init__(self, value: float, rate: float = 0.3):
        self.value, self.rate = float(value), rate

    def update(self, x: float) -> None:
        self.value += self.rate * (float(x) - self.value)


def _deadline_stop_class():
    import casadi as ca

    class DeadlineStop(ca.Callback):
        """IPOPT iteration callback: returns 1 (= stop) once ``deadline`` (perf_counter) passed.

        One solver serves every deadline (IPOPT's own wall-time option is fixed at
        construction, and rebuilding a solver costs 0.1-0.3 s).
        """

        def __init__(self, nx: int, ng: int, np_: int):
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
            n = self.sizes.get(ca.nlpsol_out(i), 0)
            return ca.Sparsity.dense(n) if n else ca.Sparsity(0, 0)

        def eval(self, arg):
            return [1 if time.perf_counter() > self.deadline else 0]

    return DeadlineStop


def _DeadlineStop(nx: int, ng: int, np_: int):  # noqa: N802 -- a lazily defined class
    return _deadline_stop_class()(nx, ng, np_)


def _template_context(horizon: int, cfg: CasadiConfig) -> PlanningContext:
    """Shape-only context (invalid agents, T steps, the NLP's ESDF grid) to build the NLP."""
    from diffusearch.types import EsdfGrid, VehicleParams

    m = cfg.max_agents
    boxes = np.zeros((m, horizon, 5))
    boxes[..., 0] = 1e4
    boxes[..., 3:] = 1.0
    n = _esdf_points(cfg)
    grid = EsdfGrid(origin_xy=np.zeros(2), resolution_m=cfg.esdf_resolution_m,
                    values=-np.ones((n, n), np.float32))
    return PlanningContext(ego_state0=np.zeros(4), vehicle=VehicleParams(), agent_boxes=boxes,
                           agent_valid=np.zeros((m, horizon), bool), esdf=grid,
                           speed_limit_mps=15.0,
                           route_centerline=np.array([[0.0, 0.0], [100.0, 0.0]]))


# ----------------------------------------------------------------------------- solving
@dataclass
class _Solved:
    actions: np.ndarray  # [T, 2]
    success: bool
    status: str
    iterations: int
    solve_s: float  # wall time of the IPOPT call [s]


def _solve(nlp: _Nlp, state0, proposal, context, cfg: CasadiConfig, stop_at: float) -> _Solved:
    """Set the parameters, warm-start from the proposal, run IPOPT until ``stop_at``
    (``time.perf_counter()`` value; inf: no deadline)."""
    k, horizon = cfg.substeps, proposal.shape[0]
    n = horizon // k
    opti, vehicle = nlp.opti, context.vehicle
    nlp.cctx.set_values(opti, _fit_world(context, proposal, nlp.agents, cfg))
    opti.set_value(nlp.p_vehicle, [float(getattr(vehicle, f)) for f in _VEHICLE_FIELDS])
    opti.set_value(nlp.p_state0, state0)
    opti.set_value(nlp.p_proposal, proposal[:, :2])
    # warm start: the proposal's controls, held per interval, and their exact rollout
    acts = actions_from_trajectory(state0[None], proposal[None], vehicle)[0]
    u0 = acts.reshape(n, k, 2).mean(axis=1)  # [N, 2]
    u0[:, 0] = np.clip(u0[:, 0], -vehicle.max_decel_mps2, vehicle.max_accel_mps2)
    u0[:, 1] = np.clip(u0[:, 1], -vehicle.max_steer_rad, vehicle.max_steer_rad)
    nodes = _rear_nodes(state0, u0, vehicle, k)  # [N+1, 4]
    opti.set_initial(nlp.u, u0.T)
    opti.set_initial(nlp.x, nodes.T)
    nlp.stop.deadline = stop_at
    t0 = time.perf_counter()
    try:
        u_val = opti.solve().value(nlp.u)
    except RuntimeError:  # infeasible / iteration, time or deadline limit: the last iterate
        u_val = opti.debug.value(nlp.u)
    solve_s = time.perf_counter() - t0
    stats = opti.stats()
    status = str(stats.get("return_status", "unknown"))
    if status == "User_Requested_Stop":
        status = "Deadline_Reached"
    u_val = np.asarray(u_val, np.float64).reshape(2, n).T
    return _Solved(actions=np.repeat(u_val, k, axis=0), success=bool(stats.get("success")),
                   status=status, iterations=int(stats.get("iter_count", -1)), solve_s=solve_s)


def _rear_nodes(state0, u_nodes, vehicle, k: int) -> np.ndarray:
    """Rear-axle node states [N+1, 4] of held controls [N, 2] (for the warm start)."""
    from diffusearch.dynamics import center_to_rear

    traj = rollout(state0[None], np.repeat(u_nodes, k, axis=0)[None], vehicle)[0]
    rear = center_to_rear(np.concatenate([state0[None], traj[k - 1::k]]),
                          vehicle.rear_axle_to_center_m)
    rear[:, 2] = np.unwrap(rear[:, 2])
    return rear


def _check_agents(context: PlanningContext, t: int) -> None:
    """Raise ValueError unless agent boxes [M, T, 5] and validity [M, T] match T steps."""
    boxes, valid = np.shape(context.agent_boxes), np.shape(context.agent_valid)
    if len(boxes) != 3 or boxes[1:] != (t, 5) or valid != boxes[:2]:
        raise ValueError(f"context.agent_boxes {boxes} / agent_valid {valid} do not match the "
                         f"proposal's {t} steps")


def _fit_world(context: PlanningContext, proposal: np.ndarray, m: int,
               cfg: CasadiConfig) -> PlanningContext:
    """The context as the NLP takes it: at most ``m`` agents (those coming closest to the
    proposal; the CasADi context pads fewer), and the ESDF resampled (bilinear) onto the NLP's
    fixed grid (``esdf_size_m`` at ``esdf_resolution_m``, same centre)."""
    from diffusearch.types import EsdfGrid

    boxes = np.asarray(context.agent_boxes, np.float64)
    valid = np.asarray(context.agent_valid, bool)
    if boxes.shape[0] > m:
        d = np.hypot(boxes[..., 0] - proposal[None, :, 0], boxes[..., 1] - proposal[None, :, 1])
        d = np.where(valid, d, np.inf).min(axis=1)  # [M] closest approach to the proposal
        keep = np.sort(np.argsort(d, kind="stable")[:m])
        boxes, valid = boxes[keep], valid[keep]
    g, n, res = context.esdf, _esdf_points(cfg), cfg.esdf_resolution_m
    x0, x1, y0, y1 = g.extent
    origin = np.array([0.5 * (x0 + x1), 0.5 * (y0 + y1)]) - 0.5 * (n - 1) * res
    gx, gy = np.meshgrid(origin[0] + res * np.arange(n), origin[1] + res * np.arange(n))
    values = g.lookup(np.stack([gx, gy], -1)).astype(np.float32)
    return dataclasses.replace(context, agent_boxes=boxes, agent_valid=valid,
                               esdf=EsdfGrid(origin_xy=origin, resolution_m=res, values=values))


def _grid_config(cfg: CasadiConfig, context: PlanningContext) -> CasadiConfig:
    """``cfg`` with the NLP's ESDF grid scaled by 1, 2 or 4 (side and resolution, so the point
    count stays) to the smallest that spans the context's grid."""
    x0, x1, y0, y1 = context.esdf.extent
    side = max(x1 - x0, y1 - y0)
    for k in (1, 2, 4):
        if cfg.esdf_size_m * k >= side - 1e-6:
            break
    if k == 1:
        return cfg
    return dataclasses.replace(cfg, esdf_size_m=cfg.esdf_size_m * k,
                               esdf_resolution_m=cfg.esdf_resolution_m * k)


def _esdf_points(cfg: CasadiConfig) -> int:
    """Points per side of the NLP's ESDF grid."""
    return int(round(cfg.esdf_size_m / cfg.esdf_resolution_m)) + 1


# ----------------------------------------------------------------------------- results
class _Scorer:
    """The shared numpy objective of one planning context (its torch mirror built once)."""

    def __init__(self, objectives, context):
        from diffusearch.objectives import breakdown, mcts_reward, torch_context

        self._objs, self._tctx = objectives, torch_context(context)
        self._reward = mcts_reward(objectives, self._tctx, compile=False)
        self._breakdown = breakdown

    def costs(self, trajs: np.ndarray) -> np.ndarray:
        """[B] objective values (>= 0) of trajectories [B, T, 4]."""
        return -np.asarray(self._reward(np.asarray(trajs, np.float64)), np.float64).reshape(-1)

    def breakdown(self, traj: np.ndarray) -> dict[str, float]:
        bd = self._breakdown(self._objs, self._tctx, np.asarray(traj, np.float64)[None])
        return {k: float(np.asarray(v).reshape(-1)[0]) for k, v in bd.items()}


def _finish(result: _Solved, proposal, state0, vehicle, scorer: _Scorer, t_start: float,
            cfg: CasadiConfig) -> Refinement:
    """Roll the solution out exactly, keep the proposal unless it improves, fill ``info``."""
    actions = result.actions
    traj = rollout(state0[None], actions[None], vehicle)[0]
    if np.all(np.isfinite(traj)):
        cost_ref, cost_prop = (float(c) for c in scorer.costs(np.stack([traj, proposal])))
    else:
        cost_ref, cost_prop = np.inf, float(scorer.costs(proposal[None])[0])
    kept = not cost_ref < cost_prop - max(1e-9, cfg.min_improvement * cost_prop)
    message = f"ipopt: {result.status} after {result.iterations} iterations"
    if kept:
        traj = proposal.copy()
        actions = actions_from_trajectory(state0[None], proposal[None], vehicle)[0]
        message += (f"; solution cost {cost_ref:.4g} is no improvement on the proposal's "
                    f"{cost_prop:.4g}: kept the proposal")
    return _refinement(traj, actions, scorer, t_start, failed=not result.success,
                       message=message, status=result.status, iterations=result.iterations,
                       kept_proposal=kept, cost=min(cost_ref, cost_prop))


def _proposal_actions(proposal, state0, vehicle) -> np.ndarray:
    """[T, 2] actions that make the bicycle follow the proposal (zeros if that fails)."""
    try:
        return actions_from_trajectory(state0[None], proposal[None], vehicle)[0]
    except Exception:  # noqa: BLE001
        return np.zeros((proposal.shape[0], 2))


def _fallback(proposal, state0, vehicle, scorer, t_start, message) -> Refinement:
    """The proposal, flagged as failed (used when the solve itself could not run)."""
    return _refinement(proposal.copy(), _proposal_actions(proposal, state0, vehicle), scorer,
                       t_start, failed=True, message=message, status="exception", iterations=0,
                       kept_proposal=True, cost=None)


def _refinement(traj, actions, scorer: _Scorer | None, t_start, *, failed, message, status,
                iterations, kept_proposal, cost) -> Refinement:
    info: dict = {"failed": bool(failed), "message": message, "status": status,
                  "iterations": int(iterations), "kept_proposal": bool(kept_proposal),
                  "emergency_brake": False}
    if scorer is not None:
        try:
            info["breakdown"] = scorer.breakdown(traj)
            if cost is None:
                cost = float(scorer.costs(traj[None])[0])
        except Exception as exc:  # noqa: BLE001
            info["message"] += f"; scoring failed: {exc!r}"
    info["reward"] = -float(cost) if cost is not None else float("nan")
    info["time_s"] = time.perf_counter() - t_start
    return Refinement(trajectory=np.asarray(traj, np.float64),
                      actions=np.asarray(actions, np.float64), info=info)


def _objectives_key(objectives) -> Any:
    """Hashable identity of an objective set (its names, weights and params)."""
    key = getattr(objectives, "key", None)
    if callable(key):
        return key()
    try:
        hash(objectives)
        return objectives
    except TypeError:
        return repr(objectives)

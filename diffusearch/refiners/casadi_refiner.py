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
   IPOPT with ``max_iter`` and a wall-time limit (``Budget.deadline_s`` if tighter), print level 0.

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

_DEFAULT_ESDF = ((481, 481), 0.25)  # planning_context's default grid: 120 m at 0.25 m
_SCORING_RESERVE_S = 0.05  # deadline share kept for the rollout and the final scoring [s]


@dataclass(frozen=True, slots=True)
class CasadiConfig:
    """Configuration of :class:`CasadiRefiner` (validated in the constructor).

    Attributes:
        horizon_steps: T, 10 Hz steps of the trajectory (must match the proposal's).
        substeps: 0.1 s Euler steps per shooting interval (nlp_dt_s = 0.1 * substeps).
        max_agents: agents in the NLP (nearest to the proposal; fewer are padded as invalid).
        esdf_resolution_m: target spacing of the ESDF spline control points in the NLP [m]
            (every n-th grid value is kept, n = round(this / grid resolution) >= 1); the
            numpy objective that accepts the result uses the full grid.
        min_improvement: the solution replaces the proposal only if it lowers the numpy
            objective by more than this fraction (and 1e-9 absolute): no change for no gain.
        max_jerk_mps3: bound on |da/dt| between consecutive controls [m/s^3].
        proposal_weight: weight of the mean squared distance to the proposal [1/m^2].
        max_iter: IPOPT iteration limit.
        max_wall_time_s: IPOPT wall-time limit [s] (``Budget.deadline_s`` can tighten it).
        tol: IPOPT convergence tolerance.
        acceptable_iter: IPOPT 'acceptable' iterations before an early stop.
    """

    horizon_steps: int = 80
    substeps: int = 2
    max_agents: int = 10
    esdf_resolution_m: float = 1.0
    min_improvement: float = 1e-6
    max_jerk_mps3: float = 8.0
    proposal_weight: float = 1e-4
    max_iter: int = 80
    max_wall_time_s: float = 0.5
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
        for name in ("max_jerk_mps3", "max_wall_time_s", "tol", "esdf_resolution_m"):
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
    copies: dict  # wall-time limit [s] -> Opti copy with that solver option
    agents: int
    vehicle: Any
    expandable: bool  # the whole graph has SX twins: expand=True and an exact Hessian


class CasadiRefiner:
    """Refine a proposal by solving the shared objectives as an NLP (see the module docstring).

    Args:
        config: a :class:`CasadiConfig`; keyword arguments override its fields
            (``get_refiner("casadi", substeps=1)``).
        objectives: objective set to build the NLP for eagerly (default
            ``ObjectiveSet.default()``); other sets passed to :meth:`refine` are built on first
            use and cached.
        vehicle: vehicle limits to build with (default: the context's vehicle on first use).
    """

    Config = CasadiConfig
    name = "casadi"

    def __init__(self, config: CasadiConfig | None = None, objectives=None, vehicle=None,
                 **overrides):
        cfg = config or CasadiConfig()
        if overrides:
            unknown = set(overrides) - {f.name for f in dataclasses.fields(CasadiConfig)}
            if unknown:
                raise ValueError(f"CasadiRefiner: unknown config fields {sorted(unknown)}")
            cfg = dataclasses.replace(cfg, **overrides)
        cfg.validate()
        self.config = cfg
        self._nlps: dict[tuple, _Nlp] = {}
        from diffusearch.objectives import ObjectiveSet
        from diffusearch.types import VehicleParams

        self._default_vehicle = vehicle or VehicleParams()
        self._get_nlp(objectives or ObjectiveSet.default(), self._default_vehicle,
                      cfg.horizon_steps, _DEFAULT_ESDF)

    # ------------------------------------------------------------------ build (once per key)
    def _get_nlp(self, objectives, vehicle, horizon: int, esdf: tuple) -> _Nlp:
        """The NLP for this objective set, vehicle, horizon and ESDF grid (shape, resolution)."""
        key = (_objectives_key(objectives), vehicle, horizon, esdf)
        if key not in self._nlps:
            if len(self._nlps) >= 4:  # bound the cache (each NLP holds its own solvers)
                self._nlps.pop(next(iter(self._nlps)))
            self._nlps[key] = _build_nlp(objectives, vehicle, horizon, esdf, self.config)
        return self._nlps[key]

    # ------------------------------------------------------------------ solve (every call)
    def refine(self, prediction: Prediction, context: PlanningContext, objectives,
               budget: Budget = Budget()) -> Refinement:
        """Solve the NLP warm-started from ``prediction.ego``.

        Args:
            prediction: the proposal (ego [T, 4]; agents are taken from ``context``).
            context: planning context (agent boxes [M, T, 5], ESDF, route, ...).
            objectives: the ObjectiveSet whose CasADi terms make the cost.
            budget: ``deadline_s`` caps IPOPT's wall time; ``simulations`` is not used.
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
            grid = (tuple(np.shape(context.esdf.values)), float(context.esdf.resolution_m))
            nlp = self._get_nlp(objectives, vehicle, proposal.shape[0], grid)
            wall = self.config.max_wall_time_s
            if budget is not None and budget.deadline_s is not None:
                # the rest of the deadline after the set-up, less a reserve for scoring
                spent = time.perf_counter() - t_start
                wall = max(min(wall, budget.deadline_s - spent - _SCORING_RESERVE_S), 1e-3)
            opti = _opti_with_limit(nlp, self.config, wall)
            result = _solve(opti, nlp, state0, proposal, context, self.config)
        except Exception as exc:  # noqa: BLE001 -- never raise into the planning loop
            return _fallback(proposal, state0, vehicle, scorer, t_start,
                             f"CasadiRefiner failed before/while solving: {exc!r}")
        return _finish(result, proposal, state0, vehicle, scorer, t_start, self.config)


# ----------------------------------------------------------------------------- NLP building
def _build_nlp(objectives, vehicle, horizon: int, esdf: tuple, cfg: CasadiConfig) -> _Nlp:
    """Build the Opti stack (variables, parameters, dynamics, bounds, cost) once."""
    import casadi as ca

    from diffusearch.objectives import casadi_context, casadi_cost

    k, n = cfg.substeps, horizon // cfg.substeps
    dt, off, wb = 0.1, vehicle.rear_axle_to_center_m, vehicle.wheelbase_m
    opti = ca.Opti()
    x, u = opti.variable(4, n + 1), opti.variable(2, n)
    p_state0, p_prop = opti.parameter(4), opti.parameter(horizon, 2)
    cctx = casadi_context(opti, _template_context(vehicle, horizon, cfg.max_agents, esdf),
                          max_agents=cfg.max_agents,
                          esdf_stride=max(1, round(cfg.esdf_resolution_m / esdf[1])))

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
    opti.subject_to(opti.bounded(0.0, x[3, :], vehicle.max_speed_mps))
    opti.subject_to(opti.bounded(-vehicle.max_decel_mps2, u[0, :], vehicle.max_accel_mps2))
    opti.subject_to(opti.bounded(-vehicle.max_steer_rad, u[1, :], vehicle.max_steer_rad))
    if n > 1:
        h = cfg.nlp_dt_s
        opti.subject_to(opti.bounded(-cfg.max_jerk_mps3 * h, ca.diff(u[0, :], 1, 1),
                                     cfg.max_jerk_mps3 * h))
        rate = vehicle.max_steer_rate_radps * h
        opti.subject_to(opti.bounded(-rate, ca.diff(u[1, :], 1, 1), rate))

    # cost: the shared objectives + the documented regulariser towards the proposal
    reg = cfg.proposal_weight * ca.sumsqr(ego[:, :2] - p_prop) / horizon
    opti.minimize(casadi_cost(objectives, ego, cctx) + reg)
    nlp = _Nlp(opti=opti, x=x, u=u, p_state0=p_state0, p_proposal=p_prop, cctx=cctx, copies={},
               agents=cfg.max_agents, vehicle=vehicle, expandable=_expandable(opti))
    _warm_up(nlp, cfg, horizon, esdf)
    return nlp


def _warm_up(nlp: _Nlp, cfg: CasadiConfig, horizon: int, esdf: tuple) -> None:
    """Solve once on an empty template world: CasADi builds its derivative functions on the
    first solve (seconds), which belongs to construction, not to the first planning call."""
    opti = _opti_with_limit(nlp, cfg, cfg.max_wall_time_s)
    ctx = _template_context(nlp.vehicle, horizon, nlp.agents, esdf)
    t = 0.1 * np.arange(1, horizon + 1)
    proposal = np.stack([5.0 * t, 0 * t, 0 * t, np.full_like(t, 5.0)], -1)
    ctx = dataclasses.replace(ctx, ego_state0=np.array([0.0, 0.0, 0.0, 5.0]))
    try:
        _solve(opti, nlp, ctx.ego_state0, proposal, ctx, cfg)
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


def _opti_with_limit(nlp: _Nlp, cfg: CasadiConfig, wall_s: float):
    """The Opti instance whose IPOPT wall-time limit is ``wall_s`` (copies cached per limit)."""
    key = round(float(wall_s), 3)
    if key not in nlp.copies:
        if len(nlp.copies) >= 8:  # bound the cache; rebuilding a copy costs ~0.1-0.3 s
            nlp.copies.pop(next(iter(nlp.copies)))
        opti = nlp.opti.copy()
        expand = nlp.expandable
        opti.solver("ipopt", {"expand": expand, "print_time": False},
                    {"print_level": 0, "sb": "yes", "max_iter": cfg.max_iter,
                     "max_wall_time": max(key, 1e-3), "tol": cfg.tol,
                     "acceptable_tol": 10 * cfg.tol, "acceptable_iter": cfg.acceptable_iter,
                     "mu_strategy": "adaptive", "warm_start_init_point": "no",
                     "hessian_approximation": "limited-memory"})
        nlp.copies[key] = opti
    return nlp.copies[key]


def _template_context(vehicle, horizon: int, agents: int, esdf: tuple) -> PlanningContext:
    """Shape-only context (``agents`` invalid agents, T steps, ESDF grid) to build the NLP."""
    from diffusearch.types import EsdfGrid

    boxes = np.zeros((agents, horizon, 5))
    boxes[..., 0] = 1e4
    boxes[..., 3:] = 1.0
    (h, w), res = esdf
    grid = EsdfGrid(origin_xy=np.zeros(2), resolution_m=res, values=-np.ones((h, w), np.float32))
    return PlanningContext(ego_state0=np.zeros(4), vehicle=vehicle, agent_boxes=boxes,
                           agent_valid=np.zeros((agents, horizon), bool), esdf=grid,
                           speed_limit_mps=15.0,
                           route_centerline=np.array([[0.0, 0.0], [100.0, 0.0]]))


# ----------------------------------------------------------------------------- solving
@dataclass
class _Solved:
    actions: np.ndarray  # [T, 2]
    success: bool
    status: str
    iterations: int


def _solve(opti, nlp: _Nlp, state0, proposal, context, cfg: CasadiConfig) -> _Solved:
    """Set the parameters, warm-start from the proposal, run IPOPT."""
    k, horizon = cfg.substeps, proposal.shape[0]
    n = horizon // k
    vehicle = nlp.vehicle
    nlp.cctx.set_values(opti, _fit_agents(context, proposal, nlp.agents))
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
    try:
        u_val = opti.solve().value(nlp.u)
    except RuntimeError:  # infeasible / iteration or time limit: take the last iterate
        u_val = opti.debug.value(nlp.u)
    stats = opti.stats()
    u_val = np.asarray(u_val, np.float64).reshape(2, n).T
    return _Solved(actions=np.repeat(u_val, k, axis=0), success=bool(stats.get("success")),
                   status=str(stats.get("return_status", "unknown")),
                   iterations=int(stats.get("iter_count", -1)))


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


def _fit_agents(context: PlanningContext, proposal: np.ndarray, m: int) -> PlanningContext:
    """Context with at most ``m`` agents: those coming closest to the proposal (the
    CasadiContext pads fewer with invalid agents far away)."""
    boxes = np.asarray(context.agent_boxes, np.float64)
    valid = np.asarray(context.agent_valid, bool)
    if boxes.shape[0] <= m:
        return context
    d = np.hypot(boxes[..., 0] - proposal[None, :, 0], boxes[..., 1] - proposal[None, :, 1])
    d = np.where(valid, d, np.inf).min(axis=1)  # [M] closest approach to the proposal
    keep = np.sort(np.argsort(d, kind="stable")[:m])
    return dataclasses.replace(context, agent_boxes=boxes[keep], agent_valid=valid[keep])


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

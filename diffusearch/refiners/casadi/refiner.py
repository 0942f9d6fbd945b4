"""CasadiRefiner: the proposal refined by an optimal-control problem (:mod:`.ocp`).

Per call (:mod:`.world`): a tracking controller's rollout of the proposal is the initial guess
(feasible, within every bound); the agent slots, the linearised ESDF, the frozen normalisers and
the objective scale are computed there; the solver runs until it converges or reaches its
iteration limit, or a ``Budget.deadline_s`` (an iteration callback). The solution's 10 Hz
actions are rolled out again (:func:`dynamics.rollout`'s equations, so the plan is dynamically
exact) and scored with the shared objective (the torch terms of the MCTS reward): the refiner
returns the proposal unless the solution lowers that objective. It never raises into the
planning loop (only malformed inputs raise ``ValueError``).
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import numpy as np

from diffusearch.dynamics import actions_from_trajectory
from diffusearch.objectives import ObjectiveSet, breakdown, torch_context
from diffusearch.refiners.casadi import ocp as _ocp
from diffusearch.refiners.casadi import world as _world
from diffusearch.refiners.base import make_config
from diffusearch.refiners.casadi.config import CasadiConfig
from diffusearch.types import (Budget, EsdfGrid, PlanningContext, Prediction, Refinement,
    RefineStatus, VehicleParams)

_OK = {"Solve_Succeeded", "Solved_To_Acceptable_Level", "SOLVER_RET_SUCCESS"}


class CasadiRefiner:
    """Refine a proposal by solving the optimal-control problem of :mod:`.ocp`.

    Args:
        config: a :class:`CasadiConfig`; keyword arguments override its fields
            (``get_refiner("casadi", max_iter=50)``).

    The problem of ``ObjectiveSet.default()`` is built in the constructor; other sets passed
    to :meth:`refine` are built on first use (or ahead of it with :meth:`prepare`) and cached
    (the world and the vehicle are parameters: one problem serves every scene).
    """

    Config = CasadiConfig
    name = "casadi"

    def __init__(self, config: CasadiConfig | None = None, **overrides):
        cfg = make_config(CasadiConfig, config, overrides, "CasadiRefiner")
        self.config = cfg
        self._ocps: dict[Any, _ocp.Ocp] = {}
        # running estimates [s] for a deadline: one solver iteration, the work after the solve
        self._iter_s, self._finish_s = _Ema(0.005), _Ema(0.01)

        self.prepare(ObjectiveSet.default())

    def prepare(self, objectives: ObjectiveSet, horizon: int | None = None) -> None:
        """Build (and cache) the problem of ``objectives`` now rather than on first use."""
        self._get_ocp(objectives, self.config.horizon_steps if horizon is None else horizon)

    def _get_ocp(self, objectives: ObjectiveSet, horizon: int) -> _ocp.Ocp:
        """The problem of this objective set and horizon (built once, then cached)."""
        key = (_objectives_key(objectives), horizon)
        if key not in self._ocps:
            if len(self._ocps) >= 6:  # bound the cache (each problem holds its own solver)
                self._ocps.pop(next(iter(self._ocps)))
            cfg = dataclasses.replace(self.config, horizon_steps=horizon)
            cfg.validate()
            self._ocps[key] = _ocp.build(objectives, horizon, cfg, _template_context(cfg))
            _warm_up(self._ocps[key])
        return self._ocps[key]

    def refine(self, prediction: Prediction, context: PlanningContext, objectives: ObjectiveSet,
               budget: Budget = Budget()) -> Refinement:
        """Solve the problem warm-started from ``prediction.ego``.

        Args:
            prediction: the proposal (ego [T, 4]; agents are taken from ``context``).
            context: planning context (agent boxes [M, T, 5], ESDF, route, ...).
            objectives: the ObjectiveSet to lower (the problem is built for it).
            budget: ``deadline_s`` stops the solver early; ``simulations`` is not used.
        Returns:
            Refinement with trajectory [T, 4], actions [T, 2], ``reward`` (minus the shared
            objective; NaN when it could not be scored), ``breakdown``, ``time_s``,
            ``message`` and ``status``: ``SKIPPED`` when the proposal's objective is already 0
            (no solve), ``FAILED`` when the solver did not converge (its status is not optimal
            or acceptable: iteration limit, deadline, ...) or raised, ``KEPT_PROPOSAL`` when
            it converged without improving on the proposal, else ``OK``. A ``FAILED`` solve
            still returns its solution if that lowers the objective.

            ``extras``: ``solver_status`` (the solver's return status string, or "skipped",
            "Deadline_Reached" when no time was left for the solve, "exception"),
            ``iterations`` (both starts), ``solve_s`` (the solver call alone),
            ``kept_proposal`` (the trajectory is the proposal; also for ``FAILED``), and, when
            the solver ran to the end, ``starts`` (1, or 2 when it was restarted from the
            proposal's path driven slower).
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
        stop_at = np.inf  # perf_counter value after which the solver stops
        if budget is not None and budget.deadline_s is not None:
            stop_at = t_start + budget.deadline_s - self._iter_s.value - self._finish_s.value
        try:
            _check_agents(context, proposal.shape[0])
            scorer = _Scorer(objectives, context)
            cost_prop = scorer.cost(proposal)
            if cost_prop <= 1e-12:  # nothing to improve: skip the solve
                return _refinement(proposal.copy(), _proposal_actions(proposal, state0, vehicle),
                                   scorer, t_start, failed=False, status="skipped",
                                   message="proposal has objective 0: nothing to refine",
                                   iterations=0, solve_s=0.0, kept_proposal=True, cost=0.0)
            problem = self._get_ocp(objectives, proposal.shape[0])
            if time.perf_counter() >= stop_at:
                return _refinement(proposal.copy(), _proposal_actions(proposal, state0, vehicle),
                                   scorer, t_start, failed=True, status="Deadline_Reached",
                                   message="Deadline_Reached before the solve: kept the "
                                           "proposal", iterations=0, solve_s=0.0,
                                   kept_proposal=True, cost=cost_prop)
            result = self._solve_scored(problem, state0, proposal, context, stop_at, scorer)
            if (problem.cfg.brake_factors and result["terms"].get("collision", 0.0) > 0
                    and time.perf_counter() < stop_at):
                # still too close to an agent: once more from the proposal's path driven
                # slower (a local solver started inside an obstacle can stall there: the
                # penalty's pushes towards the obstacle's near faces cancel along the
                # trajectory)
                start = _brake_start(problem.cfg, state0, proposal, vehicle, scorer)
                other = self._solve_scored(problem, state0, proposal, context, stop_at, scorer,
                                           start)
                result = _better(result, other)
        except Exception as exc:  # noqa: BLE001 -- never raise into the planning loop
            return _fallback(proposal, state0, vehicle, scorer, t_start,
                             f"CasadiRefiner failed before/while solving: {exc!r}")
        t_finish = time.perf_counter()
        try:
            out = _finish(result, proposal, cost_prop, state0, vehicle, scorer, t_start,
                          problem.cfg)
        except Exception as exc:  # noqa: BLE001
            return _fallback(proposal, state0, vehicle, scorer, t_start,
                             f"CasadiRefiner failed after solving ({result['status']}): "
                             f"{exc!r}")
        self._finish_s.update(time.perf_counter() - t_finish)
        return out


    def _solve_scored(self, problem, state0, proposal, context, stop_at, scorer,
                      start=None) -> dict:
        """:func:`_solve`, its plan (the exact rollout of its actions) and the plan's shared
        objective."""
        result = _solve(problem, state0, proposal, context, stop_at, start)
        if result["iterations"] > 0:
            self._iter_s.update(result["solve_s"] / result["iterations"])
        result["traj"] = _world.rollout_fast(state0, result["actions"], context.vehicle)
        if np.all(np.isfinite(result["traj"])):
            result["cost"], result["terms"] = scorer.evaluate(result["traj"])
        else:
            result["cost"], result["terms"] = np.inf, {}
        result["starts"] = 1
        return result


def _better(a: dict, b: dict) -> dict:
    """The solve with the lower shared objective (``a`` on ties); iterations, solve time and
    starts add up."""
    best = dict(b if b["cost"] < a["cost"] else a)
    for key in ("iterations", "solve_s", "starts"):
        best[key] = a[key] + b[key]
    return best


class _Ema:
    """Exponential moving average of a duration [s] (the deadline's reserve)."""

    def __init__(self, value: float, rate: float = 0.3):
        self.value, self.rate = float(value), rate

    def update(self, x: float) -> None:
        self.value += self.rate * (float(x) - self.value)


# ----------------------------------------------------------------------------- solving
def _solve(problem: _ocp.Ocp, state0, proposal, context, deadline: float, start=None) -> dict:
    """Run the solver from the proposal's warm start (until ``deadline``, a perf_counter value,
    if finite); the solution's 10 Hz actions [T, 2], status and statistics."""
    cfg = problem.cfg
    w0, lbx, ubx, p = _world.inputs(problem, state0, proposal, context, cfg, start)
    solver = problem.solver
    if np.isfinite(deadline):
        solver, stop = problem.deadline_solver()
        stop.deadline = deadline
    t0 = time.perf_counter()
    sol = solver(x0=w0, p=p, lbx=lbx, ubx=ubx, lbg=problem.lbg, ubg=problem.ubg)
    solve_s = time.perf_counter() - t0
    stats = solver.stats()
    status = str(stats.get("unified_return_status" if cfg.solver == "fatrop" else "return_status",
                           "unknown"))
    if status == "User_Requested_Stop" and np.isfinite(deadline):
        status = "Deadline_Reached"
    z, u = problem.unpack(np.asarray(sol["x"]))
    return {"actions": _world.foh_actions(z[:, 4:6], u, problem.k), "status": status,
            "success": status in _OK, "iterations": int(stats.get("iter_count", -1)),
            "solve_s": solve_s}


def _brake_start(cfg: CasadiConfig, state0, proposal, vehicle, scorer: _Scorer):
    """A :func:`world.warm_start` of the proposal's path driven slower: of its versions at
    ``cfg.brake_factors`` of its speed, the best on the shared objective."""
    starts = [_world.warm_start(state0, _world.retimed(state0, proposal, f), vehicle, cfg)
              for f in cfg.brake_factors]
    off = vehicle.rear_axle_to_center_m
    trajs = np.stack([np.column_stack([r[1:, 0] + off * np.cos(r[1:, 2]),
                                       r[1:, 1] + off * np.sin(r[1:, 2]), r[1:, 2:]])
                      for _, _, r in starts])
    return starts[int(np.argmin(scorer.costs(trajs)))]


def _warm_up(problem: _ocp.Ocp) -> None:
    """Solve once on the template world: the first solve allocates what later calls reuse."""
    ctx = _template_context(problem.cfg)
    t = 0.1 * np.arange(1, problem.cfg.horizon_steps + 1)
    proposal = np.stack([5.0 * t, 0 * t, 0 * t, np.full_like(t, 5.0)], -1)
    ctx = dataclasses.replace(ctx, ego_state0=np.array([0.0, 0.0, 0.0, 5.0]))
    try:
        _solve(problem, ctx.ego_state0, proposal, ctx, np.inf)
    except Exception:  # noqa: BLE001 -- a failed warm-up only costs time later
        pass


def _template_context(cfg: CasadiConfig) -> PlanningContext:
    """Shape-only context (invalid agents, T steps, an ESDF grid) to build the problem with."""
    m, horizon = cfg.max_agents, cfg.horizon_steps
    boxes = np.zeros((m, horizon, 5))
    boxes[..., 0] = 1e4
    boxes[..., 3:] = 1.0
    n = _ocp.esdf_points(cfg)
    grid = EsdfGrid(origin_xy=np.full(2, -0.5 * cfg.esdf_size_m),
                    resolution_m=cfg.esdf_resolution_m, values=-np.ones((n, n), np.float32))
    return PlanningContext(ego_state0=np.zeros(4), vehicle=VehicleParams(), agent_boxes=boxes,
                           agent_valid=np.zeros((m, horizon), bool), esdf=grid,
                           speed_limit_mps=15.0,
                           route_centerline=np.array([[0.0, 0.0], [100.0, 0.0]]))


def _check_agents(context: PlanningContext, t: int) -> None:
    """Raise ValueError unless agent boxes [M, T, 5] and validity [M, T] match T steps."""
    boxes, valid = np.shape(context.agent_boxes), np.shape(context.agent_valid)
    if len(boxes) != 3 or boxes[1:] != (t, 5) or valid != boxes[:2]:
        raise ValueError(f"context.agent_boxes {boxes} / agent_valid {valid} do not match the "
                         f"proposal's {t} steps")


# ----------------------------------------------------------------------------- results
class _Scorer:
    """The shared objective of one planning context (the MCTS reward's terms, torch); the
    trajectories scored last are remembered (the proposal's and the solution's scores are
    used twice: decision and the result)."""

    def __init__(self, objectives, context):
        self._objs, self._tctx, self._breakdown = objectives, torch_context(context), breakdown
        self._w = {n: float(objectives.weights[n]) for n in objectives.names}
        self._memo: dict = {}

    def evaluate(self, traj: np.ndarray) -> tuple[float, dict[str, float]]:
        """(weighted objective >= 0, {name: unweighted term}) of a trajectory [T, 4]."""
        traj = np.ascontiguousarray(traj, np.float64)
        key = traj.tobytes()
        if key not in self._memo:
            bd = self._breakdown(self._objs, self._tctx, traj[None])
            terms = {k: float(np.asarray(v).reshape(-1)[0]) for k, v in bd.items()}
            if len(self._memo) >= 4:
                self._memo.pop(next(iter(self._memo)))
            self._memo[key] = (sum(self._w[k] * terms[k] for k in self._w), terms)
        return self._memo[key]

    def cost(self, traj: np.ndarray) -> float:
        return self.evaluate(traj)[0]

    def costs(self, trajs: np.ndarray) -> np.ndarray:
        """[B] weighted objective values of trajectories [B, T, 4] (one batched call)."""
        bd = self._breakdown(self._objs, self._tctx, np.asarray(trajs, np.float64))
        total = np.zeros(len(trajs))
        for k in self._w:
            total = total + self._w[k] * np.asarray(bd[k], np.float64)
        return total


def _finish(result: dict, proposal, cost_prop: float, state0, vehicle, scorer: _Scorer,
            t_start: float, cfg: CasadiConfig) -> Refinement:
    """Keep the proposal unless the solution improves it; the typed result."""
    traj, actions, cost_ref = result["traj"], result["actions"], result["cost"]
    kept = not cost_ref < cost_prop - max(1e-9, cfg.min_improvement * cost_prop)
    message = f"{cfg.solver}: {result['status']} after {result['iterations']} iterations"
    if result["starts"] > 1:
        message += f" ({result['starts']} starts: the proposal, then its path driven slower)"
    if kept:
        traj = proposal.copy()
        actions = _proposal_actions(proposal, state0, vehicle)
        message += (f"; solution cost {cost_ref:.4g} is no improvement on the proposal's "
                    f"{cost_prop:.4g}: kept the proposal")
    return _refinement(traj, actions, scorer, t_start, failed=not result["success"],
                       message=message, status=result["status"],
                       iterations=result["iterations"], solve_s=result["solve_s"],
                       kept_proposal=kept, cost=min(cost_ref, cost_prop),
                       starts=result["starts"])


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
                       solve_s=0.0, kept_proposal=True, cost=None)


def _refinement(traj, actions, scorer: _Scorer | None, t_start, *, failed, message, status,
                iterations, solve_s, kept_proposal, cost, starts=None) -> Refinement:
    extras: dict = {"solver_status": status, "iterations": int(iterations),
                    "solve_s": float(solve_s), "kept_proposal": bool(kept_proposal)}
    if starts is not None:
        extras["starts"] = starts
    parts: dict = {}
    if scorer is not None:
        try:
            traj_cost, parts = scorer.evaluate(np.asarray(traj))
            cost = traj_cost if cost is None else cost
        except Exception as exc:  # noqa: BLE001
            message += f"; scoring failed: {exc!r}"
    if failed:
        kind = RefineStatus.FAILED
    elif status == "skipped":
        kind = RefineStatus.SKIPPED
    else:
        kind = RefineStatus.KEPT_PROPOSAL if kept_proposal else RefineStatus.OK
    return Refinement(trajectory=np.asarray(traj, np.float64),
                      actions=np.asarray(actions, np.float64),
                      reward=-float(cost) if cost is not None else float("nan"),
                      breakdown=parts, time_s=time.perf_counter() - t_start, status=kind,
                      message=message, extras=extras)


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

"""The MCTS refiner: :func:`.search.search` around the proposal."""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Literal

import numpy as np

from diffusearch import objectives as obj
from diffusearch.dynamics import actions_from_trajectory
from diffusearch.objectives import ObjectiveSet
from diffusearch.refiners.base import make_config
from diffusearch.refiners.mcts.actions import ActionGrid, make_grid
from diffusearch.refiners.mcts.search import RewardFn, SearchResult, search
from diffusearch.types import (Budget, PlanningContext, Prediction, Refinement, RefineStatus,
                               VehicleParams)

_STEER_STEP_RAD = 0.015
DEFAULT_ACCEL_GRID_MPS2: tuple[float, ...] = (-6.0, -4.0, -2.0, 0.0, 2.0)
DEFAULT_STEER_GRID_RAD: tuple[float, ...] = tuple(round(_STEER_STEP_RAD * i, 4)
                                                  for i in range(-12, 13))


@dataclass(frozen=True, slots=True)
class MCTSConfig:
    """Options of :class:`MCTSRefiner` (validated in the constructor).

    Attributes:
        accel_grid_mps2: acceleration values of the action grid [m/s^2].
        steer_grid_rad: steering values of the action grid [rad] (default: -0.18..0.18 in
            0.015 steps; the grid is their product, clipped to the vehicle limits).
        action_interval_s: how long each tree action is held (0.5 s = 5 steps; 16 levels over 8 s).
        max_accel_change_mps2: continuity: largest acceleration change between consecutive actions.
        max_steer_change_rad: continuity: largest steering change between consecutive actions.
        max_lat_accel_mps2: physical limit v^2 tan(steer) / wheelbase at the node's speed.
        c_puct: PUCT exploration constant (Q min-max normalised to [0, 1]).
        prior_sigma_accel_mps2, prior_sigma_steer_rad: std of the Gaussian prior around the grid
            action closest to the proposal's action at each depth.
        selections_per_batch: selections per reward call (virtual visits between them).
        completion: how a node's trajectory continues after its tree prefix: "track" adds to
            the proposal's actions the closed-form correction that re-converges to the
            proposal's executed path and speed profile within ``track_horizon_s``
            (:mod:`.completion`); "replay" uses the proposal's actions as they are.
        track_horizon_s: re-convergence window of "track" [s].
        action_grid: "absolute": the grid values are the actions; "residual": they are offsets
            added to the proposal's own action at every step (offset 0 = the proposal itself;
            continuity limits the change of offsets; lateral limit on proposal + offset).
        proposal_smoothing_steps: centred moving-average window [steps] applied to the
            dead-beat inversion of the proposal (``dynamics.actions_from_trajectory``), whose
            period-2 oscillation puts cm-level position jitter into the replay and with it a
            large jerk (comfort) cost the proposal itself does not have; 1 = off.
        backup: value of one simulation: best ("max") or mean child reward of the expanded leaf.
        q_normalization: min-max range of Q in PUCT: all rewards of the tree ("tree") or the
            children of the node being expanded ("siblings").
        value_transform: "log" keeps sign(R) log(1 + |R|) in the tree (monotone; tames the
            collision penalty's tail before averaging), "none" the reward itself.
        deadline_margin_s: stop this much before ``Budget.deadline_s`` (final rollout).
        compile_reward: ``compile`` of ``objectives.mcts_reward`` (None: its default policy).
        seed: tie-break seed (the search is deterministic for a given seed).
    """

    accel_grid_mps2: tuple[float, ...] = DEFAULT_ACCEL_GRID_MPS2
    steer_grid_rad: tuple[float, ...] = DEFAULT_STEER_GRID_RAD
    action_interval_s: float = 0.5
    max_accel_change_mps2: float = 2.0
    max_steer_change_rad: float = _STEER_STEP_RAD
    max_lat_accel_mps2: float = 4.0
    c_puct: float = 1.5
    prior_sigma_accel_mps2: float = 2.0
    prior_sigma_steer_rad: float = _STEER_STEP_RAD
    selections_per_batch: int = 16
    completion: Literal["track", "path", "replay"] = "replay"
    track_horizon_s: float = 3.0
    proposal_smoothing_steps: int = 3
    action_grid: Literal["absolute", "residual"] = "residual"
    backup: Literal["max", "mean"] = "max"
    q_normalization: Literal["tree", "siblings"] = "siblings"
    value_transform: Literal["log", "none"] = "log"
    deadline_margin_s: float = 0.002
    compile_reward: bool | None = None
    seed: int = 0

    def validate(self) -> None:
        """Raise ValueError naming the option and the reason."""
        positive = ("action_interval_s", "track_horizon_s", "max_lat_accel_mps2", "c_puct", "prior_sigma_accel_mps2",
                    "prior_sigma_steer_rad")
        for name in positive:
            v = getattr(self, name)
            if not np.isfinite(v) or v <= 0:
                raise ValueError(f"MCTSConfig.{name} must be finite and > 0, got {v}")
        for name in ("max_accel_change_mps2", "max_steer_change_rad", "deadline_margin_s"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"MCTSConfig.{name} must be >= 0, got {getattr(self, name)}")
        if self.selections_per_batch < 1:
            raise ValueError(f"MCTSConfig.selections_per_batch must be >= 1, "
                             f"got {self.selections_per_batch}")
        if self.proposal_smoothing_steps < 1:
            raise ValueError(f"MCTSConfig.proposal_smoothing_steps must be >= 1, "
                             f"got {self.proposal_smoothing_steps}")
        for name, allowed in (("q_normalization", ("tree", "siblings")),
                              ("value_transform", ("log", "none")),
                              ("action_grid", ("absolute", "residual")),
                              ("completion", ("track", "path", "replay")),
                              ("backup", ("max", "mean"))):
            v = getattr(self, name)
            if v not in allowed:
                quoted = [f"'{a}'" for a in allowed]
                raise ValueError(f"MCTSConfig.{name} must be {', '.join(quoted[:-1])} or "
                                 f"{quoted[-1]}, got {v!r}")
        if not self.accel_grid_mps2 or not self.steer_grid_rad:
            raise ValueError("MCTSConfig: accel_grid_mps2 and steer_grid_rad must not be empty")


class MCTSRefiner:
    """PUCT search in (acceleration, steering) space around the proposal (paper sec. 3.2).

    The reward is ``objectives.mcts_reward(objective_set, context)``: the same terms and weights
    as the diffusion guidance. Agents move as in the joint prediction (``context.agent_boxes``).
    """

    Config = MCTSConfig

    def __init__(self, config: MCTSConfig | None = None, **overrides):
        self.config = make_config(MCTSConfig, config, overrides, "MCTSRefiner")
        self._grids: dict[VehicleParams, ActionGrid] = {}

    def grid(self, vehicle: VehicleParams) -> ActionGrid:
        """The action grid for ``vehicle`` (cached)."""
        if vehicle not in self._grids:
            c = self.config
            self._grids[vehicle] = make_grid(
                c.accel_grid_mps2, c.steer_grid_rad, max_accel_change_mps2=c.max_accel_change_mps2,
                max_steer_change_rad=c.max_steer_change_rad,
                max_lat_accel_mps2=c.max_lat_accel_mps2, vehicle=vehicle)
        return self._grids[vehicle]

    def search(self, state0: np.ndarray, proposal: np.ndarray, reward_fn: RewardFn,
               vehicle: VehicleParams, budget: Budget, dt_s: float, t_start: float) -> SearchResult:
        """Run the search on any ``reward_fn(ego [B, T, 4]) -> [B]`` (no objectives needed).

        Args:
            state0: [4] current ego centre state.
            proposal: [T, 4] proposed ego trajectory (steps 1..T).
            t_start: ``time.perf_counter()`` at which the budget's deadline started.
        """
        c = self.config
        state0 = np.asarray(state0, np.float64)
        prop_actions = actions_from_trajectory(state0[None], np.asarray(proposal, np.float64)[None],
                                               vehicle, dt_s)[0]
        prop_actions = smooth_actions(prop_actions, c.proposal_smoothing_steps)
        deadline = (None if budget.deadline_s is None
                    else t_start + budget.deadline_s - c.deadline_margin_s)
        return search(
            state0, prop_actions, reward_fn, self.grid(vehicle),
            steps_per_action=max(1, int(round(c.action_interval_s / dt_s))),
            num_simulations=budget.simulations, deadline=deadline, c_puct=c.c_puct,
            prior_sigma=(c.prior_sigma_accel_mps2, c.prior_sigma_steer_rad),
            selections_per_batch=c.selections_per_batch, backup=c.backup,
            q_normalization=c.q_normalization, value_transform=c.value_transform,
            completion=c.completion, residual=c.action_grid == "residual",
            track_horizon_steps=max(1, int(round(c.track_horizon_s / dt_s))), vehicle=vehicle,
            dt_s=dt_s, seed=c.seed)

    def _perfect_proposal(self, context: PlanningContext, proposal: np.ndarray,
                          t_start: float) -> SearchResult:
        """What the search would return for a proposal of reward 0 (no node can be strictly
        better, so it keeps the proposal), without running it."""
        v = context.vehicle
        acts = actions_from_trajectory(np.asarray(context.ego_state0, np.float64)[None],
                                       np.asarray(proposal, np.float64)[None], v,
                                       context.dt_s)[0]
        acts = np.clip(smooth_actions(acts, self.config.proposal_smoothing_steps),
                       [-v.max_decel_mps2, -v.max_steer_rad], [v.max_accel_mps2, v.max_steer_rad])
        return SearchResult(
            actions=acts, trajectory=np.array(proposal, np.float64), reward=0.0,
            kept_proposal=True, proposal_reward=0.0, proposal_actions=acts, best_reward=0.0,
            principal_variation=np.zeros(1, np.int64),
            # no search ran: no tree (its readers check res.tree is not None)
            tree=None,  # type: ignore[arg-type]
            simulations=0, trajectories=1, reward_calls=1, reward_time_s=0.0,
            time_s=time.perf_counter() - t_start)

    def refine(self, prediction: Prediction, context: PlanningContext, objectives: ObjectiveSet,
               budget: Budget) -> Refinement:
        """Refine ``prediction.ego`` by MCTS under ``objectives``' MCTS reward within ``budget``.

        ``status``: ``SKIPPED`` when the proposal's reward is already 0 (the best possible: the
        search is not run), ``KEPT_PROPOSAL`` when the search found nothing better than the
        proposal (the plan is ``prediction.ego`` itself when that scores at least as well as
        the search's plan and the replay, else the replay; the actions are the replay's),
        else ``OK``; never ``FAILED`` (bad inputs raise). ``reward`` is the plan's MCTS reward;
        ``breakdown`` is not reported (empty).

        ``extras``: ``proposal_reward`` (bicycle replay of the proposal),
        ``proposal_self_reward`` (of ``prediction.ego`` itself), ``best_reward``, ``visits``
        (read-only int array: visits of the root's children), ``simulations``,
        ``trajectories``, ``reward_calls``, ``reward_time_s``, ``search_time_s``, ``depth``
        (of the plan's tree prefix).
        """
        t0 = time.perf_counter()
        c = self.config
        _check_inputs(prediction, context)
        reward_fn = obj.mcts_reward(objectives, context, compile=c.compile_reward)
        # the proposal itself (not its replay): at least as good -> return it unchanged
        self_reward = float(reward_fn(np.asarray(prediction.ego, np.float64)[None])[0])
        perfect = self_reward >= 0.0  # rewards are <= 0: nothing can beat a perfect proposal
        if perfect:
            res = self._perfect_proposal(context, prediction.ego, t0)
        else:
            res = self.search(context.ego_state0, prediction.ego, reward_fn, context.vehicle,
                              budget, context.dt_s, t0)
        traj, acts = res.trajectory, res.actions
        reward, kept = res.reward, res.kept_proposal
        if self_reward >= reward:
            traj, acts = np.array(prediction.ego, np.float64), res.proposal_actions
            reward, kept = self_reward, True
        visits = (res.root_visits.copy() if res.tree is not None else np.zeros(0, np.int64))
        visits.setflags(write=False)
        extras = {
            "proposal_reward": res.proposal_reward, "proposal_self_reward": self_reward,
            "best_reward": res.best_reward, "visits": visits,
            "simulations": res.simulations, "trajectories": res.trajectories,
            "reward_calls": res.reward_calls, "reward_time_s": res.reward_time_s,
            "search_time_s": res.time_s, "depth": len(res.principal_variation) - 1,
        }
        status = (RefineStatus.SKIPPED if perfect else
                  RefineStatus.KEPT_PROPOSAL if kept else RefineStatus.OK)
        return Refinement(trajectory=traj, actions=acts, reward=reward,
                          time_s=time.perf_counter() - t0, status=status, extras=extras)


def smooth_actions(actions: np.ndarray, window: int) -> np.ndarray:
    """Centred moving average of ``actions`` [T, 2] over ``window`` steps (edges repeated)."""
    if window <= 1:
        return actions
    lo = window // 2
    pad = np.concatenate([np.repeat(actions[:1], lo, 0), actions,
                          np.repeat(actions[-1:], window - 1 - lo, 0)])
    c = np.concatenate([np.zeros((1, actions.shape[1])), np.cumsum(pad, 0)])
    return (c[window:] - c[:-window]) / window


def _check_inputs(prediction: Prediction, context: PlanningContext) -> None:
    """ValueError naming the field for a malformed proposal or current state."""
    ego = np.asarray(prediction.ego)
    if ego.ndim != 2 or ego.shape[1] != 4 or ego.shape[0] < 1:
        raise ValueError(f"MCTSRefiner: prediction.ego must be [T, 4], got {ego.shape}")
    if not np.all(np.isfinite(ego)):
        raise ValueError("MCTSRefiner: prediction.ego contains NaN or inf")
    s0 = np.asarray(context.ego_state0)
    if s0.shape != (4,) or not np.all(np.isfinite(s0)):
        raise ValueError(f"MCTSRefiner: context.ego_state0 must be a finite [4], got {s0}")

"""PLUTO-style rule-based post-processing of a learned proposal (the paper's comparison).

As PLUTO (``src/post_processing/trajectory_evaluator.py``) post-processes its learned candidates:

1. Candidates: the proposal itself (index 0) and perturbations of it: lateral offsets along its
   own normal times speed scalings (the path re-timed: the speed factor goes from 1 to
   ``scale``), both blended in with a half-cosine over ``ramp_s``.
2. Each candidate is forward-simulated with the nuPlan-style LQR tracker and kinematic bicycle
   (:func:`diffusearch.tracker.track`, all candidates in one batch); the scores are those of the
   simulated motion, while the output is the selected candidate plan itself (as in PLUTO and
   PDM-Closed), so a kept proposal is returned unchanged.
3. Score: the PDM/PLUTO rule-based scorer
   (:func:`diffusearch.scoring.score_candidates`, ``variant="pluto"``: multiplicative
   no at-fault collision, drivable area, driving direction; weighted progress 5, TTC 5, speed
   limit 2, comfort 2) + ``closeness_weight`` x exp(-mean L2 to the proposal / ``closeness_m``),
   the stand-in for PLUTO's "+ 0.25 x learned score".
4. The best candidate wins (ties: the earliest, so the proposal). The emergency brake is the
   planner's stage after every refiner (:func:`diffusearch.refiners.base.emergency_brake`).

``Budget.deadline_s``: when a full call is estimated (running average) to take longer than the
deadline, only the proposal's speed scalings are evaluated (no lateral offsets).

The scorer needs the map, so ``context.scene`` must be set (``objectives.planning_context`` does);
without it, or if anything fails, the proposal is returned with status ``FAILED``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from types import MappingProxyType

import numpy as np

from diffusearch import objectives as obj
from diffusearch.dynamics import actions_from_trajectory, rollout
from diffusearch.objectives import ObjectiveSet
from diffusearch.refiners.base import make_config
from diffusearch.scoring import score_candidates
from diffusearch.tracker import track
from diffusearch.types import (AgentType, Budget, PlanningContext, Prediction, Refinement,
                               RefineStatus)

__all__ = ["PlutoConfig", "PlutoRefiner", "perturb_candidates"]


@dataclass(frozen=True, slots=True)
class PlutoConfig:
    """Options of :class:`PlutoRefiner`.

    Attributes:
        lateral_offsets_m: lateral shifts of the proposal [m] (left positive).
        speed_scales: re-timings of the proposal (1.0 = unchanged, 0.0 = stand still).
        ramp_s: time over which a lateral offset is blended in [s].
        closeness_weight: weight of the closeness-to-proposal term (PLUTO: 0.25 x learned score).
        closeness_m: length scale of the closeness term [m].
    """

    lateral_offsets_m: tuple[float, ...] = (0.0, -0.5, 0.5, -1.0, 1.0)
    speed_scales: tuple[float, ...] = (1.0, 0.75, 0.5, 0.25, 0.0)
    ramp_s: float = 3.0
    closeness_weight: float = 0.25
    closeness_m: float = 2.0

    def validate(self) -> None:
        """Raise ValueError naming the field if a value is out of range."""
        if not self.lateral_offsets_m or not self.speed_scales:
            raise ValueError("PlutoConfig: lateral_offsets_m and speed_scales must be non-empty")
        if min(self.speed_scales) < 0:
            raise ValueError(f"PlutoConfig.speed_scales must be >= 0, got {self.speed_scales}")
        for name in ("ramp_s", "closeness_m"):
            if not getattr(self, name) > 0:
                raise ValueError(f"PlutoConfig.{name} must be > 0, got {getattr(self, name)}")
        if self.closeness_weight < 0:
            raise ValueError("PlutoConfig: closeness_weight must be >= 0")


class PlutoRefiner:
    """Rule-based candidate selection around the proposal (see the module docstring)."""

    Config = PlutoConfig
    name = "pluto"

    def __init__(self, config: PlutoConfig | None = None, **overrides):
        self.config = make_config(PlutoConfig, config, overrides, "PlutoRefiner")
        self._full_s: float | None = None  # running estimate of a full-set call [s]

    def refine(self, prediction: Prediction, context: PlanningContext,
               objectives: ObjectiveSet | None, budget: Budget = Budget()) -> Refinement:
        """Select the best tracked candidate around ``prediction.ego``.

        Args:
            prediction: proposal (ego [T, 4]) and the agents' predicted speeds/types.
            context: planning context; ``context.scene`` provides the map for the scorer.
            objectives: the shared ObjectiveSet (only reported in ``reward`` and ``breakdown``,
                not optimised).
            budget: ``deadline_s``: when a full call is estimated (running average of the
                previous ones) to take longer, only the proposal and its speed scalings
                (no lateral offsets) are evaluated; ``simulations`` is not used.
        Returns:
            Refinement (trajectory [T, 4] = the winning candidate, actions [T, 2]) with the
            shared objective's ``reward`` and ``breakdown`` (NaN / empty without objectives),
            ``status`` ``KEPT_PROPOSAL`` when the proposal (candidate 0) won, ``OK`` when
            another candidate did, ``FAILED`` (the proposal, ``message`` says why) when the
            selection raised. ``extras`` (empty when it failed): ``candidate`` (index of the
            winner, 0 = the proposal), ``num_candidates``, ``score`` (winner),
            ``proposal_score``, ``lateral_offset_m``, ``speed_scale`` (of the winner),
            ``score_terms`` ({scorer term: value} of the winner, read-only),
            ``reduced_candidates`` (the deadline left only the speed scalings).
        """
        t0 = time.perf_counter()
        proposal = np.asarray(prediction.ego, np.float64)
        state0 = np.asarray(context.ego_state0, np.float64)
        if proposal.ndim != 2 or proposal.shape[1] != 4 or not np.all(np.isfinite(proposal)):
            raise ValueError(f"PlutoRefiner: prediction.ego must be a finite [T, 4] array, "
                             f"got shape {proposal.shape}")
        try:
            if context.scene is None:
                raise ValueError("context.scene is None (the rule-based scorer needs the map)")
            deadline = None if budget is None else budget.deadline_s
            reduced = (deadline is not None and self._full_s is not None
                       and self._full_s > deadline)
            offsets = (0.0,) if reduced else self.config.lateral_offsets_m
            traj, actions, extras = self._select(proposal, state0, prediction, context, offsets)
            extras["reduced_candidates"] = bool(reduced)
            status = (RefineStatus.KEPT_PROPOSAL if extras["candidate"] == 0
                      else RefineStatus.OK)
            message = ""
        except Exception as exc:  # noqa: BLE001 -- never raise into the planning loop
            traj = proposal.copy()
            actions = actions_from_trajectory(state0[None], proposal[None], context.vehicle)[0]
            extras, status = {}, RefineStatus.FAILED
            message = f"PlutoRefiner: kept the proposal: {exc!r}"
        reward, parts, error = _objective_info(objectives, context, traj)
        time_s = time.perf_counter() - t0
        if status is not RefineStatus.FAILED and not extras.get("reduced_candidates"):
            f = self._full_s
            self._full_s = time_s if f is None else f + 0.3 * (time_s - f)
        return Refinement(trajectory=traj, actions=actions, reward=reward, breakdown=parts,
                          time_s=time_s, status=status, message=message + error, extras=extras)

    def _select(self, proposal, state0, prediction, context, offsets):
        cfg = self.config
        # 1. candidates: proposal + lateral offsets x speed scalings
        plans, offsets, scales = perturb_candidates(state0, proposal, offsets, cfg.speed_scales,
                                                    cfg.ramp_s, context.dt_s)
        # 2. forward simulation with the LQR tracker + bicycle, one batch
        k, t = plans.shape[:2]
        tracked = track(np.repeat(state0[None], k, axis=0), plans, context.vehicle, steps=t,
                        dt_s=context.dt_s)
        states = np.asarray(tracked.states, np.float64)
        # 3. rule-based score + closeness to the proposal
        speed, kinds = _agent_speed_type(prediction, context)
        scores = score_candidates(states, context.scene, context.agent_boxes, context.agent_valid,
                                  speed, kinds, variant="pluto",
                                  route_centerline=context.route_centerline)
        dist = np.hypot(*(plans[..., :2] - proposal[None, :, :2]).transpose(2, 0, 1)).mean(-1)
        total = (np.asarray(scores.total, np.float64)
                 + cfg.closeness_weight * np.exp(-dist / cfg.closeness_m))
        best = int(np.argmax(total))  # first maximum: the proposal wins ties
        # as in PLUTO/PDM the output is the selected plan (its tracked motion only scored it):
        # the proposal itself, or the bicycle rollout of the controls that follow the candidate
        actions = actions_from_trajectory(state0[None], plans[best][None], context.vehicle,
                                          context.dt_s)[0]
        traj = proposal.copy() if best == 0 else rollout(state0[None], actions[None],
                                                         context.vehicle, context.dt_s)[0]
        extras = {"candidate": best, "num_candidates": k, "score": float(total[best]),
                  "proposal_score": float(total[0]), "lateral_offset_m": float(offsets[best]),
                  "speed_scale": float(scales[best]),
                  "score_terms": MappingProxyType({n: float(np.asarray(v)[best])
                                                   for n, v in scores.terms.items()})}
        return traj, actions, extras


def perturb_candidates(state0: np.ndarray, proposal: np.ndarray, offsets_m, scales,
                       ramp_s: float, dt_s: float = 0.1):
    """Lateral-offset x speed-scaled variants of a proposal.

    Args:
        state0: [4] current centre state.
        proposal: [T, 4] proposal (centre states, steps 1..T).
        offsets_m: L lateral offsets [m] (left of the proposal's heading positive).
        scales: S speed scalings (>= 0).
        ramp_s: blend-in time of the offsets [s].
    Returns:
        (plans [K, T, 4], offsets [K], scales [K]) with K = L * S; the proposal itself
        (offset 0, scale 1) is always candidate 0.
    """
    offsets = np.asarray(offsets_m, np.float64)
    scal = np.asarray(scales, np.float64)
    t = proposal.shape[0]
    tt = dt_s * np.arange(1, t + 1)
    ramp = np.where(tt < ramp_s, 0.5 - 0.5 * np.cos(np.pi * tt / ramp_s), 1.0)  # [T] 0 -> 1
    # re-time along the path: the speed factor blends from 1 to `scale` over the ramp, and
    # the distance travelled per step is the proposal's times that factor -> [S, T]
    path = np.concatenate([state0[None], proposal])  # [T+1, 4]
    seg = np.hypot(*np.diff(path[:, :2], axis=0).T)  # [T]
    s = np.concatenate([[0.0], np.cumsum(seg)])  # [T+1]
    factor = 1.0 + (scal[:, None] - 1.0) * ramp[None]  # [S, T]
    q = np.cumsum(seg[None] * factor, axis=1)
    head = np.unwrap(path[:, 2])
    x, y, h = np.interp(q, s, path[:, 0]), np.interp(q, s, path[:, 1]), np.interp(q, s, head)
    v = factor * proposal[None, :, 3]
    # lateral offset along the normal, ramped in the same way: [L, 1, T]
    d = offsets[:, None, None] * ramp[None, None, :]
    px = x[None] - d * np.sin(h)[None]  # [L, S, T]
    py = y[None] + d * np.cos(h)[None]
    heading = np.broadcast_to(h[None], px.shape).copy()
    # the heading follows the shifted path where the ego moves (>= 1 cm per step)
    prev_x = np.concatenate([np.full(px.shape[:2] + (1,), state0[0]), px[..., :-1]], -1)
    prev_y = np.concatenate([np.full(py.shape[:2] + (1,), state0[1]), py[..., :-1]], -1)
    dx, dy = px - prev_x, py - prev_y
    moving = np.hypot(dx, dy) > 1e-2
    path_h = heading + ((np.arctan2(dy, dx) - heading + np.pi) % (2 * np.pi) - np.pi)
    heading = np.where(moving & (np.abs(path_h - heading) < 0.5), path_h, heading)
    speed = np.broadcast_to(v[None], px.shape)
    plans = np.stack([px, py, heading, speed], -1).reshape(-1, t, 4)
    off_k = np.repeat(offsets, scal.size)
    sc_k = np.tile(scal, offsets.size)
    other = ~((off_k == 0.0) & (sc_k == 1.0))  # the proposal itself is always candidate 0
    plans = np.concatenate([proposal[None], plans[other]])
    off_k = np.concatenate([[0.0], off_k[other]])
    sc_k = np.concatenate([[1.0], sc_k[other]])
    return plans, off_k, sc_k


def _agent_speed_type(prediction: Prediction, context: PlanningContext):
    """Agent speeds [M, T] and types [M] matching ``context.agent_boxes``."""
    boxes = np.asarray(context.agent_boxes, np.float64)
    m, t = boxes.shape[:2]
    if prediction.agents.shape[:2] == (m, t):
        return (np.asarray(prediction.agents[..., 3], np.float64),
                np.asarray(prediction.agent_type, np.int8))
    # finite differences of the boxes (the context holds agents the prediction lacks)
    xy = boxes[..., :2]
    d = np.diff(xy, axis=1, prepend=xy[:, :1])
    speed = np.hypot(d[..., 0], d[..., 1]) / context.dt_s
    if t > 1:
        speed[:, 0] = speed[:, 1]
    return speed, np.full(m, int(AgentType.CAR), np.int8)


def _objective_info(objectives, context, traj: np.ndarray) -> tuple[float, dict, str]:
    """The shared objective's (reward, breakdown) of the result (for comparison tables) and
    the message suffix when scoring failed (NaN, {} without objectives or on failure)."""
    if objectives is None:
        return float("nan"), {}, ""
    reward = float("nan")
    try:
        tctx = obj.torch_context(context)  # built once for both calls
        r = obj.mcts_reward(objectives, tctx, compile=False)(traj[None])
        reward = float(np.asarray(r).reshape(-1)[0])
        parts = {k: float(np.asarray(v).reshape(-1)[0])
                 for k, v in obj.breakdown(objectives, tctx, traj[None]).items()}
    except Exception as exc:  # noqa: BLE001
        return reward, {}, f"; objective scoring failed: {exc!r}"
    return reward, parts, ""

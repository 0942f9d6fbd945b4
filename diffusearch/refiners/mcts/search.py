"""PUCT Monte Carlo tree search over discrete (acceleration, steering) actions (paper sec. 3.2).

One *simulation* = selection (PUCT from the root to an unexpanded node) -> expansion (all
feasible children) -> simulation (each child's full-horizon trajectory by the kinematic bicycle,
scored with the reward) -> backup of one value along the path (``eq:mcts_backup``). Several
selections are collected per reward call with virtual visits (``selections_per_batch``) so the
children of all their leaves are scored as ONE batch.

Completion (how every evaluated trajectory covers the full horizon): a node at depth ``d`` fixes
the actions of intervals ``0..d-1``; every later step ``k`` gets the proposal's own action
``proposal_actions[k]`` (the bicycle-model inversion of the proposal), as is (``completion=
"replay"``, drifts from wherever the prefix left the ego) or plus the closed-form correction of
:func:`.completion.track_completion` that re-converges to the proposal's executed trajectory
(``"track"``). With an empty prefix both reproduce the proposal.

Result: the most-visited path; if its reward is not higher than the proposal's own (the root's
trajectory), the proposal replay is returned instead (``SearchResult.kept_proposal``).

Details that the paper leaves open (and are documented in docs/MCTS.md):
* Values: the tree stores ``v = g(R)`` with ``g = sign(R) log(1 + |R|)`` by default
  (``value_transform="log"``; "none" keeps R). g is monotone, so every comparison of single
  trajectories is unchanged; it compresses the heavy tail of collision penalties (R ~ -1e4 next
  to R ~ -1 for a merely uncomfortable plan) before Q is averaged and normalised.
* Q of an unvisited child is its own evaluated value (``init_value``); after the first backup
  it is the running mean of eq:mcts_backup.
* The value backed up by a simulation is the best (``backup="max"``) or mean reward of the
  expanded leaf's children (a terminal leaf backs up its own reward).
* Q is min-max normalised so ``c_puct`` is scale free. Default ("siblings"): over the children
  of the node being selected from, because one colliding branch (reward ~ -1e4) would otherwise
  squash every other difference in the tree to ~0 and leave the prior in charge. Option "tree":
  over all rewards evaluated so far, argmax((Q - r_min) / (r_max - r_min) + c U) =
  argmax(Q + c (r_max - r_min) U).
* The root is expanded before the first simulation, so the root's children's visits sum to
  the number of simulations.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Callable, Literal

import numpy as np

from diffusearch.refiners.mcts.actions import (
    ActionGrid,
    feasible_children,
    gaussian_prior,
    interval_actions,
    nearest_action,
    rollout_tan,
)
from diffusearch.refiners.mcts.completion import ramp_inverses, track_completion
from diffusearch.refiners.mcts.tree import Tree
from diffusearch.types import DT_S, VehicleParams

RewardFn = Callable[[np.ndarray], np.ndarray]  # ego [B, T, 4] centre states -> [B] reward <= 0


@dataclass(frozen=True)
class SearchResult:
    """Outcome of :func:`search`.

    Attributes:
        actions: [T, 2] actions of the plan (tree prefix along the most-visited path + completion).
        trajectory: [T, 4] the bicycle-model trajectory of ``actions`` (steps 1..T).
        reward: reward of ``trajectory``.
        kept_proposal: True when the search's result was not better than the proposal, so
            ``actions``/``trajectory`` are the proposal's replay.
        proposal_reward: reward of the pure proposal replay (the root's trajectory).
        proposal_actions: [T, 2] the actions of that replay (clipped to the vehicle limits).
        best_reward: best reward of any trajectory evaluated.
        principal_variation: [d + 1] node indices root -> plan leaf.
        tree: the search tree (arrays, ``tree.size`` nodes).
        simulations: simulations run (= sum of the root's children's visits).
        trajectories: number of full trajectories scored.
        reward_calls: number of calls of the reward function.
        reward_time_s: wall time inside the reward function.
        time_s: wall time of the whole search.
    """

    actions: np.ndarray
    trajectory: np.ndarray
    reward: float
    kept_proposal: bool
    proposal_reward: float
    proposal_actions: np.ndarray
    best_reward: float
    principal_variation: np.ndarray
    tree: Tree
    simulations: int
    trajectories: int
    reward_calls: int
    reward_time_s: float
    time_s: float

    @property
    def root_visits(self) -> np.ndarray:
        """[K] visit counts of the root's children."""
        return self.tree.visits[self.tree.children(0)]


class _Search:
    """State of one search (the tree plus running statistics); used only by :func:`search`."""

    # set by :func:`search` after construction
    backup: Literal["max", "mean"]
    q_normalization: Literal["tree", "siblings"]
    log_values: bool

    def __init__(self, state0, proposal_actions, reward_fn, grid, steps_per_action, capacity,
                 prior_sigma, vehicle, dt_s, seed, completion="replay", track_horizon_steps=30,
                 residual=False):
        self.state0 = np.asarray(state0, np.float64)
        self.prop = np.asarray(proposal_actions, np.float64)
        self.reward_fn, self.grid, self.vehicle, self.dt_s = reward_fn, grid, vehicle, dt_s
        t = self.prop.shape[0]
        self.h = steps_per_action
        self.max_depth = -(-t // steps_per_action)
        self.step_interval = np.arange(t) // steps_per_action  # [T] action interval of each step
        # lookup tables: index a < A is grid action a, index A + k is the proposal at step k
        prop = np.clip(self.prop, [-vehicle.max_decel_mps2, -vehicle.max_steer_rad],
                       [vehicle.max_accel_mps2, vehicle.max_steer_rad])
        self.accel_table = np.concatenate([grid.accel_mps2, prop[:, 0]]).astype(np.float32)
        self.steer_table = np.concatenate([grid.steer_rad, prop[:, 1]])
        self.tan_table = np.tan(self.steer_table).astype(np.float32)
        self.residual, self.prop_clipped = residual, prop
        self.completion_index = grid.num_actions + np.arange(t)  # [T]
        self.completion = completion
        self.track = completion in ("track", "path")
        if self.track:  # the proposal as executed from state0, steps 0..T
            ref = rollout_tan(self.state0, self.accel_table[None, self.completion_index],
                              self.tan_table[None, self.completion_index], vehicle, dt_s)[0]
            self.reference = np.concatenate([self.state0[None], ref])
            self.track_steps = max(1, int(track_horizon_steps))
            self.inverses = ramp_inverses(min(self.track_steps, t))
        self.sigma = prior_sigma
        # closest discrete action to the proposal's (mean) action in each interval  [D]
        self.prop_interval = interval_actions(self.prop, steps_per_action)  # [D, 2]
        self.centers = nearest_action(grid, self.prop_interval, *prior_sigma)
        if residual:  # grid values are offsets: the prior's centre is the zero offset
            self.centers[:] = nearest_action(grid, np.zeros(2))
        self.rng = np.random.default_rng(seed)
        self.tree = Tree.allocate(capacity, self.max_depth)
        self.r_min, self.r_max = np.inf, -np.inf
        self.child_q_inv = np.zeros(capacity)  # [N] 1 / (max - min) of Q over each node's children
        self.reward_calls = self.trajectories = 0
        self.reward_time_s = self.last_call_s = 0.0

    # ------------------------------------------------------------------ simulation (rollouts)
    def rollout_paths(self, paths: np.ndarray):
        """[B, D] action per interval (-1 = completion) -> [B, T, 4] traj, [B, T] accel and
        [B, T] tan(steering) (float32), [B, T] steering before any tracking correction."""
        pa = paths[:, self.step_interval]  # [B, T]
        if self.residual:  # proposal's action + the grid offset (0 in the completion)
            v = self.vehicle
            off = np.maximum(pa, 0)
            acc = np.clip(self.prop_clipped[:, 0] + np.where(pa >= 0, self.grid.accel_mps2[off], 0),
                          -v.max_decel_mps2, v.max_accel_mps2).astype(np.float32)
            steer = np.clip(self.prop_clipped[:, 1] + np.where(pa >= 0, self.grid.steer_rad[off], 0),
                            -v.max_steer_rad, v.max_steer_rad)
            tan = np.tan(steer).astype(np.float32)
        else:
            idx = np.where(pa >= 0, pa, self.completion_index)
            acc, tan, steer = self.accel_table[idx], self.tan_table[idx], self.steer_table[idx]
        traj = rollout_tan(self.state0, acc, tan, self.vehicle, self.dt_s)
        if self.track:  # second pass: corrected completion from the prefix's end state
            k0 = (paths >= 0).sum(1) * self.h
            sel = np.flatnonzero((k0 > 0) & (k0 < pa.shape[1]))
            if sel.size:
                acc, tan = acc.copy(), tan.copy()
                acc[sel], tan[sel] = track_completion(
                    traj[sel], k0[sel], acc[sel], tan[sel], self.reference, self.inverses,
                    self.track_steps, self.vehicle, self.dt_s, self.completion == "track")
                traj[sel] = rollout_tan(self.state0, acc[sel], tan[sel], self.vehicle, self.dt_s)
        return traj, acc, tan, steer

    def score(self, traj: np.ndarray) -> np.ndarray:
        t0 = time.perf_counter()
        r = np.asarray(self.reward_fn(traj), np.float64).reshape(traj.shape[0])
        self.last_call_s = time.perf_counter() - t0
        self.reward_time_s += self.last_call_s
        self.reward_calls += 1
        self.trajectories += traj.shape[0]
        if not np.all(np.isfinite(r)):
            raise ValueError(f"MCTS reward_fn returned {np.sum(~np.isfinite(r))} "
                             "non-finite rewards")
        if self.log_values:
            r = np.sign(r) * np.log1p(np.abs(r))
        self.r_min, self.r_max = min(self.r_min, float(r.min())), max(self.r_max, float(r.max()))
        return r

    # ------------------------------------------------------------------ expansion
    def init_root(self) -> None:
        tr = self.tree
        tr.size = 1
        tr.parent[0], tr.action[0], tr.depth[0] = -1, self.centers[0], 0
        tr.state[0] = self.state0
        self.expand(np.zeros(1, np.int64), evaluate_leaves=True)

    def expand(self, leaves: np.ndarray, evaluate_leaves: bool = False) -> np.ndarray:
        """Create and score all feasible children of ``leaves`` [L] (one reward call).

        Returns:
            [L] value to back up per leaf (max or mean child reward, see ``self.backup``).
        """
        tr, n0 = self.tree, self.tree.size
        base = self.prop_interval[np.minimum(tr.depth[leaves], self.max_depth - 1), 1]
        ch = feasible_children(self.grid, tr.action[leaves], tr.state[leaves, 3],
                               self.vehicle.wheelbase_m,
                               base if self.residual else None)  # [L, K]
        pr = gaussian_prior(self.grid, ch, self.centers[tr.depth[leaves]], *self.sigma)
        pr *= 1.0 + 1e-9 * self.rng.random(pr.shape)  # seeded tie-break between equal priors
        li, ki = np.nonzero(ch >= 0)  # row-major: the children of each leaf are contiguous
        b = li.shape[0]
        tr.reserve(b)
        new = np.arange(n0, n0 + b)
        par = leaves[li]
        tr.parent[new], tr.action[new] = par, ch[li, ki]
        tr.depth[new] = tr.depth[par] + 1
        tr.prior[new] = pr[li, ki]
        tr.path[new] = tr.path[par]
        tr.path[new, tr.depth[par]] = ch[li, ki]
        counts = np.bincount(li, minlength=leaves.shape[0])
        starts = n0 + np.concatenate([[0], np.cumsum(counts)[:-1]])
        tr.child_start[leaves], tr.child_count[leaves] = starts, counts
        paths = np.concatenate([tr.path[leaves], tr.path[new]]) if evaluate_leaves else tr.path[new]
        traj = self.rollout_paths(paths)[0]
        r = self.score(traj)
        if evaluate_leaves:
            tr.init_value[leaves] = tr.q[leaves] = r[: leaves.shape[0]]
            r, traj = r[leaves.shape[0]:], traj[leaves.shape[0]:]
        end = np.minimum(tr.depth[new] * self.h, traj.shape[1]) - 1
        tr.state[new] = traj[np.arange(b), end]
        tr.init_value[new] = tr.q[new] = r
        tr.size = n0 + b
        self.update_child_ranges(leaves)
        off = starts - n0
        if self.backup == "max":
            return np.maximum.reduceat(r, off)
        return np.add.reduceat(r, off) / counts

    # ------------------------------------------------------------------ selection
    def select(self, c_puct: float, inv_tree_range: float) -> list[int]:
        """PUCT descent from the root to an unexpanded (or terminal) node; returns the path.

        Score of child a of node s: ``Q(s,a) / range + c_puct P(s,a) sqrt(sum_b N(s,b)) /
        (1 + N(s,a))`` with ``range`` = max - min of Q over the node's children ("siblings",
        cached per node in ``child_q_inv``) or over the tree (``inv_tree_range``); dropping the
        ``- min`` of min-max normalisation does not change the argmax.
        """
        tr = self.tree
        cs, cc, q, prior, visits, cvis = (tr.child_start, tr.child_count, tr.q, tr.prior,
                                          tr.visits, tr.child_visits)
        inv = self.child_q_inv if self.q_normalization == "siblings" else None
        node, path = 0, [0]
        s = int(cs[0])
        while s >= 0:  # sequential axis: tree depth; children are one vector op
            e = s + int(cc[node])
            w = inv[node] if inv is not None else inv_tree_range
            k = c_puct * math.sqrt(cvis[node])
            score = q[s:e] * w + k * prior[s:e] / (1.0 + visits[s:e])
            node = s + int(score.argmax())
            path.append(node)
            s = int(cs[node])
        return path

    def update_child_ranges(self, nodes: np.ndarray) -> None:
        """Recompute the sibling Q range of the (expanded) ``nodes`` [K] (one reduceat each)."""
        tr = self.tree
        if self.child_q_inv.shape[0] < tr.capacity:
            grown = np.zeros(tr.capacity)
            grown[: self.child_q_inv.shape[0]] = self.child_q_inv
            self.child_q_inv = grown
        start = tr.child_start[nodes]
        idx = np.stack([start, start + tr.child_count[nodes]], 1).ravel()
        q = tr.q[: tr.size + 1]  # reduceat needs idx < len; capacity > size always
        rng = np.maximum.reduceat(q, idx)[::2] - np.minimum.reduceat(q, idx)[::2]
        self.child_q_inv[nodes] = np.where(rng > 0, 1.0 / np.where(rng > 0, rng, 1.0), 0.0)


def search(state0: np.ndarray, proposal_actions: np.ndarray, reward_fn: RewardFn,
           grid: ActionGrid, *, steps_per_action: int = 5, num_simulations: int | None = 256,
           deadline: float | None = None, c_puct: float = 1.5,
           prior_sigma: tuple[float, float] = (2.0, 0.015), selections_per_batch: int = 16,
           backup: Literal["max", "mean"] = "max",
           q_normalization: Literal["tree", "siblings"] = "siblings",
           value_transform: Literal["log", "none"] = "log",
           completion: Literal["replay", "track", "path"] = "replay",
           track_horizon_steps: int = 30, residual: bool = False,
           vehicle: VehicleParams = VehicleParams(),
           dt_s: float = DT_S, seed: int = 0) -> SearchResult:
    """Run the MCTS refinement around a proposal.

    Args:
        state0: [4] current ego centre state (x, y, heading, speed), map frame.
        proposal_actions: [T, 2] the proposal's (acceleration, steering), e.g. from
            :func:`diffusearch.dynamics.actions_from_trajectory`; T = horizon steps.
        reward_fn: ego trajectories [B, T, 4] -> [B] rewards (<= 0, higher is better).
        grid: discrete actions and continuity successors (:func:`.actions.make_grid`).
        steps_per_action: steps each action is held (5 = 0.5 s at 10 Hz).
        num_simulations: simulation budget (None: only the deadline counts).
        deadline: absolute ``time.perf_counter()`` time to stop by (anytime), or None.
        c_puct: exploration constant on min-max normalised Q.
        prior_sigma: (acceleration [m/s^2], steering [rad]) std of the Gaussian prior.
        selections_per_batch: selections per reward call (virtual visits between them: a
            selected path counts as visited at its current Q until its value is backed up).
        backup: value of a simulation: "max" or "mean" reward of the new children.
        q_normalization: min-max normalise Q over all rewards in the tree ("tree") or over
            the children of each node ("siblings").
        value_transform: "log": the tree holds sign(R) log(1 + |R|); "none": R itself.
        completion: after a node's prefix, "replay" the proposal's actions or "track" (re-
            converge to the proposal's executed trajectory within ``track_horizon_steps``) or
            track only its "path" (lateral; the accelerations are replayed).
        residual: the grid's values are offsets added to the proposal's action of each step
            (continuity then applies to the offsets); False: absolute actions.
        seed: seeds the tie-break jitter of the priors (the search is deterministic).
    Returns:
        :class:`SearchResult`.
    Raises:
        ValueError: neither a simulation budget nor a deadline, or non-finite rewards.
    """
    t_start = time.perf_counter()
    if num_simulations is None and deadline is None:
        raise ValueError("MCTS search: give num_simulations or a deadline (else it never stops)")
    limit = num_simulations if num_simulations is not None else np.iinfo(np.int64).max
    k = grid.successors.shape[1]
    cap = 1 + k * (1 + (limit if num_simulations is not None else 512))
    if completion not in ("replay", "track", "path"):
        raise ValueError(f"MCTS search: completion must be 'replay', 'track' or 'path', "
                         f"got {completion!r}")
    st = _Search(state0, proposal_actions, reward_fn, grid, steps_per_action, cap, prior_sigma,
                 vehicle, dt_s, seed, completion, track_horizon_steps, residual)
    st.backup, st.q_normalization = backup, q_normalization
    st.log_values = value_transform == "log"
    st.init_root()
    tr, sims, per_sel_s, call_s = st.tree, 0, 0.0, 0.0
    while sims < limit:  # sequential axis: simulations (in batches of selections)
        now = time.perf_counter()
        todo = min(selections_per_batch, limit - sims)
        if deadline is not None:  # anytime: shrink the last batches to what still fits
            left = deadline - now - call_s
            todo = min(todo, int(left / per_sel_s)) if per_sel_s > 0 else todo
            if todo < 1 or left <= 0:
                break
        inv_range = 1.0 / (st.r_max - st.r_min) if st.r_max > st.r_min else 0.0
        paths, leaves = [], []
        for _ in range(todo):
            p = st.select(c_puct, inv_range)
            # virtual visit: count the visit now, keep Q (tr.q is only recomputed at the backup
            # below), so the next selection of this batch sees a smaller exploration bonus only
            tr.visits[p] += 1
            tr.child_visits[p[:-1]] += 1
            paths.append(p)
            leaves.append(p[-1])
        leaves_a = np.asarray(leaves)
        uniq = np.unique(leaves_a)
        values = tr.init_value[uniq].copy()  # terminal leaves back up their own reward
        grow = uniq[(tr.child_start[uniq] < 0) & (tr.depth[uniq] < st.max_depth)]
        if grow.size:
            values[np.searchsorted(uniq, grow)] = st.expand(grow)
        v = values[np.searchsorted(uniq, leaves_a)]  # [selections]
        nodes = np.concatenate(paths)  # backup, eq:mcts_backup: W += R, Q = W / N
        np.add.at(tr.value_sum, nodes, np.repeat(v, [len(p) for p in paths]))
        tr.q[nodes] = tr.value_sum[nodes] / tr.visits[nodes]
        if q_normalization == "siblings":
            st.update_child_ranges(np.unique(np.concatenate([p[:-1] for p in paths])))
        sims += len(paths)
        # conservative cost model of the next batch: fixed part (one reward call) + per selection
        dt = time.perf_counter() - now
        call_s = max(call_s, st.last_call_s)
        per_sel_s = max(per_sel_s, (dt - st.last_call_s) / len(paths), 1e-6)
    tr.q[0] = tr.init_value[0]
    pv = tr.principal_variation()
    raw = (lambda v: float(np.sign(v) * np.expm1(abs(v)))) if st.log_values else float
    # never worse than the proposal on its own reward: keep it unless the plan is strictly better
    kept = not tr.init_value[pv[-1]] > tr.init_value[0]
    traj, acc, tan, steer = st.rollout_paths(tr.path[0 if kept else pv[-1]][None])
    # exact steering where no tracking correction changed it (arctan(float32 tan) is not)
    exact = kept or not st.track
    acts = np.stack([acc[0].astype(np.float64),
                     steer[0] if exact else np.arctan(tan[0].astype(np.float64))], -1)
    return SearchResult(
        actions=acts, trajectory=traj[0], kept_proposal=bool(kept),
        reward=raw(tr.init_value[0 if kept else pv[-1]]),
        proposal_reward=raw(tr.init_value[0]), proposal_actions=st.prop_clipped.copy(),
        best_reward=raw(tr.init_value[: tr.size].max()),
        principal_variation=pv, tree=tr, simulations=sims, trajectories=st.trajectories,
        reward_calls=st.reward_calls, reward_time_s=st.reward_time_s,
        time_s=time.perf_counter() - t_start)

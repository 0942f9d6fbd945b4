"""MCTS core: closed-form rollout, action grid, analytic bandits, budget and determinism.

These tests drive :func:`diffusearch.refiners.mcts.search` with analytic reward functions of
the trajectory (tiny worlds whose optimum is known), no objectives or scenes needed.
"""

import time

import numpy as np
import pytest

from diffusearch.dynamics import rollout
from diffusearch.refiners.mcts import MCTSConfig, MCTSRefiner, make_grid, rollout_cumsum, search
from diffusearch.types import Budget, RefineStatus, VehicleParams

VEH = VehicleParams()
STATE0 = np.array([10.0, -5.0, 0.2, 10.0])


def _grid(**kw):
    c = MCTSConfig(**kw)
    return MCTSRefiner(c).grid(VEH)


def _target_reward(target_actions: np.ndarray, state0=STATE0, heading_weight: float = 30.0):
    """Reward = -(mean speed error + w * mean heading error) to the trajectory of
    ``target_actions`` [T, 2]: 0 exactly at the target, so the optimal sequence is known."""
    target = rollout(state0[None], target_actions[None], VEH)[0]

    def reward(ego):
        return -(np.abs(ego[..., 3] - target[None, :, 3]).mean(-1)
                 + heading_weight * np.abs(ego[..., 2] - target[None, :, 2]).mean(-1))

    return reward


def _piecewise(seq, steps_per_action: int, horizon: int = 80) -> np.ndarray:
    """[horizon, 2] actions holding each (accel, steer) of ``seq`` for ``steps_per_action``."""
    out = np.zeros((horizon, 2))
    for k, a in enumerate(seq):
        out[k * steps_per_action:(k + 1) * steps_per_action] = a
    return out


def test_closed_form_rollout_matches_euler_model():
    rng = np.random.default_rng(0)
    acts = np.stack([rng.normal(-1.0, 4.0, (64, 80)), rng.normal(0, 0.3, (64, 80))], -1)
    for s0 in (STATE0, np.array([1.0e4, -3.0e3, -3.0, 0.3])):  # far from the origin, near stop
        ref = rollout(np.repeat(s0[None], 64, 0), acts, VEH)
        got = rollout_cumsum(s0, acts, VEH)
        assert got.shape == (64, 80, 4)
        assert np.abs(got - ref).max() < 2e-3  # float32 core, map-frame float64 offsets
        assert (got[..., 3] >= 0).all()


def test_grid_continuity_and_physical_limits():
    g = make_grid((-9.0, -4.0, -2.0, 0.0, 2.0, 5.0), (-0.7, -0.02, 0.0, 0.02),
                  max_accel_change_mps2=2.0, max_steer_change_rad=0.02, max_lat_accel_mps2=4.0,
                  vehicle=VEH)
    assert g.accel_mps2.min() >= -VEH.max_decel_mps2 and g.accel_mps2.max() <= VEH.max_accel_mps2
    assert np.abs(g.steer_rad).max() <= VEH.max_steer_rad
    for a in range(g.num_actions):
        s = g.successors[a][g.successors[a] >= 0]
        assert np.all(np.abs(g.accel_mps2[s] - g.accel_mps2[a]) <= 2.0 + 1e-9)
        assert np.all(np.abs(g.steer_rad[s] - g.steer_rad[a]) <= 0.02 + 1e-9)
        assert a in s  # holding the action is always allowed


def test_bandit_single_level_most_visited_is_best():
    """One action held for the whole horizon: a 9-armed bandit around the proposal."""
    grid = _grid()
    target = np.tile([-2.0, 0.015], (80, 1))  # a diagonal neighbour of the proposal's (0, 0)
    res = search(STATE0, np.zeros((80, 2)), _target_reward(target), grid, steps_per_action=80,
                 num_simulations=64, vehicle=VEH)
    best_child = res.tree.children(0)[np.argmax(res.root_visits)]
    assert np.allclose(grid.values[res.tree.action[best_child]], [-2.0, 0.015])
    assert res.reward > -1e-3


@pytest.mark.parametrize("steps_per_action,seq", [
    (40, [(-2.0, 0.015), (0.0, 0.03)]),
    (10, [(-2.0, 0.015), (-2.0, 0.03), (0.0, 0.015), (2.0, 0.0)]),  # then 4 s of proposal
])
@pytest.mark.parametrize("batch", [1, 8, 16])
def test_finds_known_optimal_action_sequence(steps_per_action, seq, batch):
    """A sequence off the proposal (all zeros) that continuity allows: found exactly."""
    target = _piecewise(seq, steps_per_action)
    res = search(STATE0, np.zeros((80, 2)), _target_reward(target), _grid(),
                 steps_per_action=steps_per_action, num_simulations=256,
                 selections_per_batch=batch, vehicle=VEH)
    np.testing.assert_allclose(res.actions, target, atol=1e-6)
    assert res.reward > -1e-4 and res.proposal_reward < -1.0


@pytest.mark.parametrize("budget", [1, 32, 100, 256])
def test_root_visits_sum_to_budget_and_tree_is_consistent(budget):
    res = search(STATE0, np.zeros((80, 2)), _target_reward(np.tile([-2.0, 0.0], (80, 1))),
                 _grid(), num_simulations=budget, vehicle=VEH)
    tr = res.tree
    assert res.simulations == budget and res.root_visits.sum() == budget
    expanded = np.flatnonzero(tr.child_start[: tr.size] >= 0)
    for n in expanded:  # test-only walk: sum_b N(s, b) bookkeeping and Q = W / N
        c = tr.children(n)
        assert tr.child_visits[n] == tr.visits[c].sum()
        assert np.all(tr.parent[c] == n) and np.all(tr.depth[c] == tr.depth[n] + 1)
    v = np.flatnonzero(tr.visits[1: tr.size] > 0) + 1
    np.testing.assert_allclose(tr.q[v], tr.value_sum[v] / tr.visits[v])


def test_virtual_visit_batches_cut_reward_calls():
    target = _piecewise([(-2.0, 0.015), (-2.0, 0.03), (0.0, 0.015), (2.0, 0.0)], 10)
    kw = dict(steps_per_action=10, vehicle=VEH)
    a, b = (search(STATE0, np.zeros((80, 2)), _target_reward(target), _grid(),
                   selections_per_batch=k, **kw) for k in (1, 8))
    assert b.reward_calls <= 1 + 256 // 8 < a.reward_calls / 4  # terminal leaves need no call
    assert b.reward >= a.reward - 1e-6


def test_same_seed_same_plan():
    reward = _target_reward(np.tile([-4.0, 0.03], (80, 1)))
    ref = MCTSRefiner(MCTSConfig(seed=3))
    runs = [ref.search(STATE0, rollout(STATE0[None], np.zeros((1, 80, 2)), VEH)[0], reward, VEH,
                       Budget(simulations=128), 0.1, time.perf_counter()) for _ in range(2)]
    np.testing.assert_array_equal(runs[0].trajectory, runs[1].trajectory)
    np.testing.assert_array_equal(runs[0].root_visits, runs[1].root_visits)


@pytest.mark.parametrize("deadline_s", [0.02, 0.06])
def test_deadline_respected(deadline_s):
    """Anytime search: overrun <= 5 ms. The machine is shared, so one run may be descheduled by
    other processes; the best of three runs must meet the bound and none may be grossly late."""
    reward = _target_reward(np.tile([-4.0, 0.03], (80, 1)))
    ref = MCTSRefiner(MCTSConfig())
    # the first search of a process pays one-time set-up (not part of the anytime guarantee)
    ref.search(STATE0, np.zeros((80, 4)) + STATE0, reward, VEH, Budget(simulations=4), 0.1,
               time.perf_counter())
    elapsed, sims = [], []
    for _ in range(3):
        t0 = time.perf_counter()
        res = ref.search(STATE0, np.zeros((80, 4)) + STATE0, reward, VEH,
                         Budget(simulations=None, deadline_s=deadline_s), 0.1, t0)
        elapsed.append(time.perf_counter() - t0)
        sims.append(res.simulations)
        assert res.root_visits.sum() == res.simulations
    assert min(elapsed) <= deadline_s + 0.005, elapsed
    assert max(elapsed) <= deadline_s + 0.05, elapsed
    if deadline_s >= 0.06:
        assert max(sims) >= 8  # the search did real work


def test_deadline_only_budget_grows_the_tree():
    reward = _target_reward(np.tile([-2.0, 0.0], (80, 1)))
    res = search(STATE0, np.zeros((80, 2)), reward, _grid(), num_simulations=None,
                 deadline=time.perf_counter() + 0.3, vehicle=VEH)
    assert res.tree.size > 1 + 9 * 513 or res.simulations < 513  # grew past the first capacity
    assert res.root_visits.sum() == res.simulations


def test_bad_budget_and_config_rejected():
    with pytest.raises(ValueError, match="num_simulations or a deadline"):
        search(STATE0, np.zeros((80, 2)), lambda e: -np.ones(len(e)), _grid(),
               num_simulations=None, deadline=None)
    with pytest.raises(ValueError, match="c_puct"):
        MCTSRefiner(MCTSConfig(c_puct=-1.0))
    with pytest.raises(ValueError, match="non-finite"):
        search(STATE0, np.zeros((80, 2)), lambda e: np.full(len(e), np.nan), _grid())


def test_a_perfect_proposal_skips_the_search_with_the_same_plan():
    """Reward 0 is the best possible: refine returns the proposal without searching, exactly
    what the search would have kept."""
    from diffusearch.planner import Planner
    from diffusearch.synthetic import make_scenario

    scene = make_scenario("free_road", seed=0)
    planner = Planner(refiner="mcts", proposal="constant_velocity", budget=Budget(simulations=32))
    plan = planner.plan(scene)
    ref = plan.refinement
    assert ref.extras["proposal_self_reward"] == 0.0 and ref.extras["simulations"] == 0
    assert ref.status is RefineStatus.SKIPPED
    full = planner.refiner.search(scene.ego_state, plan.prediction.ego,
                                  lambda e: np.zeros(len(e)), scene.vehicle,
                                  Budget(simulations=32), scene.dt_s, time.perf_counter())
    assert full.kept_proposal and full.simulations == 32
    np.testing.assert_allclose(plan.trajectory, plan.prediction.ego)

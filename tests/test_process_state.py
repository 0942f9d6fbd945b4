"""Process-global behaviour made explicit: the compile policy of ``objectives.mcts_reward`` and
the simulator's re-seeding of the global RNGs (same defaults as before)."""

import random

import numpy as np
import pytest
import torch

from diffusearch import objectives as ob
from diffusearch.baselines import IDMPlanner
from diffusearch.objectives import compile as comp
from diffusearch.sim import simulate
from diffusearch.synthetic import make_scenario


@pytest.fixture
def policy(monkeypatch):
    """The default policy and fresh counters, restored afterwards; no env override."""
    monkeypatch.delenv("DIFFUSEARCH_COMPILE", raising=False)
    old = ob.compile_policy()
    ob.reset_compile_state()
    yield
    ob.compile_policy(old)
    ob.reset_compile_state()


def test_compile_policy_defaults_are_the_documented_ones():
    p = ob.CompilePolicy()
    assert (p.after_trajectories, p.min_batch, p.dynamo_cache_size_limit) == (20_000, 256, 64)
    assert (comp.COMPILE_AFTER_TRAJECTORIES, comp.COMPILE_MIN_BATCH) == (20_000, 256)
    with pytest.raises(ValueError, match="CompilePolicy.min_batch"):
        ob.CompilePolicy(min_batch=0)


def test_compile_policy_counts_per_set_and_resets(policy):
    objs = ob.ObjectiveSet.default()
    key = objs.key()
    ob.compile_policy(after_trajectories=600, min_batch=256)
    assert not comp._compile_wanted(key, 255, None)  # below min_batch: eager, not counted
    assert ob.scored_trajectories(objs) == 0
    assert not comp._compile_wanted(key, 300, None)
    assert comp._compile_wanted(key, 300, None)  # 600 scored: compiling switches on
    assert ob.scored_trajectories(objs) == 600
    ob.reset_compile_state()
    assert ob.scored_trajectories(objs) == 0 and not comp._compile_wanted(key, 300, None)
    assert comp._compile_wanted(key, 10, True) and not comp._compile_wanted(key, 10**6, False)


def test_env_forces_and_call_overrides(policy, monkeypatch):
    key = ob.ObjectiveSet.default().key()
    monkeypatch.setenv("DIFFUSEARCH_COMPILE", "1")
    assert comp._compile_wanted(key, 1, None) and not comp._compile_wanted(key, 1, False)
    monkeypatch.setenv("DIFFUSEARCH_COMPILE", "0")
    ob.compile_policy(after_trajectories=0, min_batch=1)
    assert not comp._compile_wanted(key, 10**6, None)


def test_eager_scoring_leaves_dynamo_alone(policy):
    """The cache limit is raised only when a kernel is compiled, not on import or eager use."""
    import torch._dynamo

    old = torch._dynamo.config.cache_size_limit
    torch._dynamo.config.cache_size_limit = 3
    try:
        scene = make_scenario("free_road", 1)
        from diffusearch.proposals import constant_velocity_prediction

        pred = constant_velocity_prediction(scene)
        ctx = ob.planning_context(scene, pred, esdf_resolution_m=1.0)
        batch = np.repeat(pred.ego[None], 300, 0)
        for _ in range(3):  # 900 < 20 000 trajectories: eager under the default policy
            ob.mcts_reward(ob.ObjectiveSet.default(), ctx)(batch)
        assert torch._dynamo.config.cache_size_limit == 3
    finally:
        torch._dynamo.config.cache_size_limit = old


def _global_states():
    return (random.getstate(), np.random.get_state()[1].tobytes(),
            torch.get_rng_state().numpy().tobytes())


def test_global_rng_reseeding_is_an_explicit_option():
    scene = make_scenario("free_road", 1)
    random.seed(11), np.random.seed(11), torch.manual_seed(11)
    before = _global_states()
    off = simulate(scene, IDMPlanner(), duration_s=2.0, reseed_global_rngs=False)
    assert _global_states() == before  # the simulator itself draws no global randomness
    on = simulate(scene, IDMPlanner(), duration_s=2.0)
    assert _global_states() != before  # the default re-seeds before every planning call
    np.testing.assert_array_equal(off.ego, on.ego)
    np.testing.assert_array_equal(off.plans, on.plans)


class _DrawsGlobal:
    """A planner that draws from numpy's global RNG (a stand-in for a stochastic planner)."""

    def __init__(self):
        self.draws = []
        self._idm = IDMPlanner()

    def plan(self, scene):
        self.draws.append(np.random.random())
        return self._idm.plan(scene)


def test_reseeding_makes_global_draws_reproducible_per_step():
    scene = make_scenario("free_road", 1)
    a, b = _DrawsGlobal(), _DrawsGlobal()
    np.random.seed(1)
    simulate(scene, a, duration_s=1.0, seed=4)
    np.random.seed(2)
    simulate(scene, b, duration_s=1.0, seed=4)
    assert a.draws == b.draws and len(set(a.draws)) == len(a.draws)

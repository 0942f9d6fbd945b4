"""Planner API: the four stages, bad input, user objectives, proposal sources."""

import dataclasses

import numpy as np
import pytest

from diffusearch.types import Budget, Refinement, RefineStatus, Tracks

import diffusearch.synthetic  # noqa: E402,F401
from diffusearch import objectives  # noqa: E402

from diffusearch.planner import Planner  # noqa: E402


pytestmark = pytest.mark.usefixtures("batch1_torch")  # see tests/conftest.py


@pytest.fixture(scope="module")
def free_road():
    from diffusearch.synthetic import make_scenario

    return make_scenario("free_road", 1)


def _planner(**kw):
    kw.setdefault("proposal", "constant_velocity")
    return Planner(esdf_resolution_m=1.0, budget=kw.pop("budget", Budget(simulations=64)), **kw)


def test_plan_stages_and_info(free_road):
    plan = _planner().plan(free_road)
    assert plan.initial.shape == plan.trajectory.shape == (80, 4)
    assert np.all(np.isfinite(plan.trajectory))
    assert list(plan.timings_s) == ["proposal", "context", "refine", "emergency_brake"]
    assert plan.time_s >= sum(plan.timings_s.values()) > 0
    assert set(plan.breakdown) == set(objectives.ObjectiveSet.default().names)
    assert isinstance(plan.reward, float) and plan.reward <= 0.0
    assert plan.proposal_source == "constant_velocity" and plan.emergency_brake is False
    ref = plan.refinement
    assert isinstance(ref, Refinement)
    # a proposal of reward 0 cannot be beaten (rewards are <= 0): the search is skipped
    skipped = ref.extras["proposal_self_reward"] == 0.0
    assert ref.extras["simulations"] == (0 if skipped else 64)
    assert (ref.status is RefineStatus.SKIPPED) == skipped
    assert plan.prediction.source == "constant_velocity"
    # the prediction holds every agent observed now (complete_prediction)
    now = free_road.agents.valid[:, free_road.current]
    assert set(plan.prediction.agent_ids) == set(free_road.agents.ids[now])


def test_scene_without_agents_plans(free_road):
    empty = dataclasses.replace(free_road, agents=Tracks.empty(free_road.ego.num_steps))
    plan = _planner().plan(empty)
    assert plan.prediction.agents.shape == (0, 80, 4)
    assert not plan.emergency_brake and np.all(np.isfinite(plan.trajectory))


def test_nan_ego_state_is_a_clear_error(free_road):
    x = free_road.ego.x.copy()
    x[0, free_road.current] = np.nan
    bad = dataclasses.replace(free_road, ego=dataclasses.replace(free_road.ego, x=x))
    with pytest.raises(ValueError, match=r"ego\.x.*NaN"):
        _planner().plan(bad)


def test_ego_outside_the_map_is_a_clear_error(free_road):
    y = free_road.ego.y.copy()
    y[0, :] += 500.0
    bad = dataclasses.replace(free_road, ego=dataclasses.replace(free_road.ego, y=y))
    with pytest.raises(ValueError, match="ego outside the map"):
        _planner().plan(bad)


def test_bad_configuration_rejected():
    with pytest.raises(ValueError, match="proposal"):
        Planner(proposal="bogus")
    with pytest.raises(KeyError, match="registered"):
        Planner(refiner="bogus", proposal="constant_velocity")
    with pytest.raises(ValueError, match="budget"):
        Planner(proposal="constant_velocity", budget=Budget(simulations=None))
    with pytest.raises(TypeError, match="unknown option"):
        Planner(proposal="constant_velocity", refiner_config={"bogus": 1})


def test_user_objective_is_used_by_the_refiner(free_road):
    """A term registered with the decorator changes the plan once it is in the set."""
    import torch

    @dataclasses.dataclass(frozen=True)
    class CapParams(objectives.ObjectiveParams):
        cap_mps: float = 8.0

    @objectives.objective("test_speed_cap", weight=50.0, params=CapParams)
    def speed_cap(ego, tctx, p):
        return torch.relu(ego[..., 3] - p.cap_mps).square().mean(-1)

    try:
        base = _planner().plan(free_road)
        objs = objectives.ObjectiveSet.default().including("test_speed_cap")
        capped = _planner(objectives=objs).plan(free_road)
    finally:
        objectives.unregister("test_speed_cap")
    assert "test_speed_cap" in capped.breakdown
    assert capped.trajectory[:, 3].mean() < base.trajectory[:, 3].mean() - 1.0
    base_cap_cost = np.square(np.clip(base.trajectory[:, 3] - 8.0, 0, None)).mean()
    assert capped.breakdown["test_speed_cap"] < 0.8 * base_cap_cost


def test_callable_proposal_and_same_seed_same_plan(free_road):
    from diffusearch.proposals import expert_prediction

    a = _planner(proposal=expert_prediction, seed=5).plan(free_road)
    b = _planner(proposal=expert_prediction, seed=5).plan(free_road)
    np.testing.assert_array_equal(a.trajectory, b.trajectory)
    np.testing.assert_allclose(a.initial, free_road.expert(80)[0])


def test_emergency_brake_when_the_plan_collides(free_road):
    """The "none" refiner keeps a colliding proposal; stage 4 must brake."""
    from diffusearch.proposals import constant_velocity_prediction
    from diffusearch.synthetic import make_scenario

    scene = make_scenario("stopped_vehicle", 0)

    def colliding(sc):  # ego driving straight through the stopped car, 3x its speed
        p = constant_velocity_prediction(sc)
        s0 = sc.ego_state
        t = 0.1 * np.arange(1, 81)
        ego = p.ego.copy()
        ego[:, 0] = s0[0] + 3 * s0[3] * np.cos(s0[2]) * t
        ego[:, 1] = s0[1] + 3 * s0[3] * np.sin(s0[2]) * t
        ego[:, 3] = 3 * s0[3]
        return dataclasses.replace(p, ego=ego)

    plan = _planner(refiner="none", proposal=colliding).plan(scene)
    assert plan.emergency_brake
    assert plan.trajectory[-1, 3] < plan.initial[-1, 3]


@pytest.mark.parametrize("refiner", ["none", "mcts", "pluto", "casadi"])
def test_one_emergency_brake_stage_after_every_refiner(monkeypatch, refiner):
    """Refiners do not brake; the planner runs its brake check exactly once per cycle."""
    from diffusearch import planner as planner_module
    from diffusearch.refiners import base
    from diffusearch.synthetic import make_scenario

    calls = []

    def counted(*args, **kw):
        calls.append(1)
        return base.emergency_brake(*args, **kw)

    monkeypatch.setattr(planner_module, "emergency_brake", counted)
    plan = _planner(refiner=refiner).plan(make_scenario("stopped_vehicle", 0))
    assert len(calls) == 1 and isinstance(plan.emergency_brake, bool)
    assert not hasattr(plan.refinement, "emergency_brake")
    assert not {"emergency_brake", "emergency_checked"} & set(plan.refinement.extras)


def test_emergency_brake_only_when_braking_postpones_the_collision():
    """A faster car closing in from behind: braking would bring the collision earlier."""
    from diffusearch import objectives as obj
    from diffusearch.proposals import constant_velocity_prediction
    from diffusearch.refiners import emergency_brake, first_collision
    from diffusearch.synthetic import make_scenario

    scene = make_scenario("free_road", 0)
    pred = constant_velocity_prediction(scene)
    ctx = obj.planning_context(scene, pred, esdf_resolution_m=1.0)
    s0 = np.asarray(scene.ego_state, np.float64)
    t = ctx.dt_s * np.arange(1, pred.ego.shape[0] + 1)
    heading = np.array([np.cos(s0[2]), np.sin(s0[2])])

    def agent_at(offset_m, speed_mps):  # [1, T, 5] box on the ego's line, constant speed
        xy = s0[:2] + (offset_m + speed_mps * t)[:, None] * heading
        box = np.concatenate([xy, np.full((len(t), 1), s0[2]), np.tile([4.5, 1.9], (len(t), 1))], 1)
        return dataclasses.replace(ctx, agent_boxes=box[None], agent_valid=np.ones((1, len(t)), bool))

    actions = np.zeros((pred.ego.shape[0], 2))
    follower = agent_at(-12.0, s0[3] + 8.0)  # catches up within 1.5 s
    assert first_collision(pred.ego, follower, 30) >= 0
    traj, _, braked = emergency_brake(pred.ego, actions, follower)
    assert not braked and traj is pred.ego
    leader = agent_at(12.0, max(s0[3] - 8.0, 0.0))  # the ego catches up with a slower car
    traj, _, braked = emergency_brake(pred.ego, actions, leader)
    assert braked and traj[-1, 3] < pred.ego[-1, 3]


def test_model_proposal(free_road):
    planner = Planner.from_pretrained(esdf_resolution_m=1.0, budget=Budget(simulations=32))
    plan = planner.plan(free_road)
    assert plan.prediction.source and np.all(np.isfinite(plan.trajectory))
    assert plan.timings_s["proposal"] > 0


def test_one_planning_context_per_guided_cycle(free_road, monkeypatch):
    """The guided model proposal and the refiner share the cycle's one context: built once
    (before the proposal, for guidance), then given the prediction (``with_prediction``)."""
    from diffusearch.objectives import context as context_module

    built, given = [], []  # planner and model reach both through the objectives package
    real_build, real_give = context_module.planning_context, context_module.with_prediction
    monkeypatch.setattr(objectives, "planning_context",
                        lambda *a, **k: built.append(1) or real_build(*a, **k))
    monkeypatch.setattr(objectives, "with_prediction",
                        lambda *a, **k: given.append(1) or real_give(*a, **k))
    planner = Planner.from_pretrained(esdf_resolution_m=1.0, budget=Budget(simulations=8))
    plan = planner.plan(free_road)
    assert built == [1] and given == [1]
    assert np.isfinite(plan.trajectory).all()


def test_unguided_sample_gives_the_refiner_its_agents_or_its_ego_plan():
    from diffusearch.synthetic import make_scenario

    scene = make_scenario("lead_brake", 0)  # agents present: guidance has something to act on
    kw = dict(esdf_resolution_m=1.0, refiner="none", budget=Budget(simulations=8))
    guided = Planner.from_pretrained(**kw).plan(scene).prediction
    free = Planner.from_pretrained(guidance=False, **kw).plan(scene).prediction
    assert not np.allclose(guided.ego, free.ego)  # guidance moved the plan
    assert not np.allclose(guided.agents, free.agents)  # and, in the joint sample, the agents
    world = Planner.from_pretrained(unguided_sample="world", **kw).plan(scene).prediction
    prior = Planner.from_pretrained(unguided_sample="prior", **kw).plan(scene).prediction
    np.testing.assert_array_equal(world.ego, guided.ego)
    np.testing.assert_array_equal(world.agents, free.agents)
    np.testing.assert_array_equal(prior.ego, free.ego)
    np.testing.assert_array_equal(prior.agents, guided.agents)
    with pytest.raises(ValueError, match="Planner.unguided_sample"):
        Planner(proposal="constant_velocity", unguided_sample="free")


def test_two_priors_keep_the_better_of_two_half_budget_searches():
    from diffusearch.synthetic import make_scenario

    scene = make_scenario("lead_brake", 0)
    kw = dict(esdf_resolution_m=1.0, refiner="mcts")
    guided = Planner.from_pretrained(budget=Budget(simulations=8), **kw).plan(scene)
    free = Planner.from_pretrained(unguided_sample="prior", budget=Budget(simulations=8),
                                   **kw).plan(scene)
    both = Planner.from_pretrained(unguided_sample="both", budget=Budget(simulations=16),
                                   **kw).plan(scene)
    rewards = (guided.refinement.reward, free.refinement.reward)
    assert both.refinement.reward == max(rewards)
    winner = guided if rewards[0] >= rewards[1] else free
    np.testing.assert_array_equal(both.initial, winner.initial)
    np.testing.assert_array_equal(both.refinement.trajectory, winner.refinement.trajectory)
    assert both.proposal_source == winner.proposal_source
    np.testing.assert_array_equal(both.prediction.agents, guided.prediction.agents)


def test_the_unguided_sample_stops_at_the_proposal_deadline(monkeypatch):
    from diffusearch.model import DiffusionModel
    from diffusearch.synthetic import make_scenario

    deadlines = []
    real = DiffusionModel.propose
    monkeypatch.setattr(DiffusionModel, "propose", lambda self, *a, **k: deadlines.append(
        k.get("deadline")) or real(self, *a, **k))
    planner = Planner.from_pretrained(unguided_sample="both", esdf_resolution_m=1.0,
                                      budget=Budget(simulations=4, deadline_s=30.0))
    planner.plan(make_scenario("lead_brake", 0))
    assert len(deadlines) == 2 and deadlines[0] is not None and deadlines[1] == deadlines[0]


def test_plan_runs_on_one_torch_thread_and_restores_the_callers(free_road):
    """Two intra-op threads stalled the cycle to seconds on the 2-core machine (docs/MCTS.md)."""
    import torch

    from diffusearch.proposals import constant_velocity_prediction

    seen = []

    def proposal(scene):
        seen.append(torch.get_num_threads())
        return constant_velocity_prediction(scene)

    torch.set_num_threads(2)  # the fixture restores the original afterwards
    _planner(proposal=proposal).plan(free_road)
    assert seen == [1] and torch.get_num_threads() == 2
    _planner(proposal=proposal, num_threads=None).plan(free_road)
    assert seen == [1, 2]


def test_deadline_covers_the_whole_cycle(free_road):
    """A proposal that uses up the deadline leaves no refinement: the proposal is the plan."""
    import time

    from diffusearch.planner import EMERGENCY_RESERVE_S
    from diffusearch.proposals import constant_velocity_prediction

    def slow(sc):
        time.sleep(0.05)
        return constant_velocity_prediction(sc)

    planner = _planner(proposal=slow, budget=Budget(simulations=None, deadline_s=0.04))
    plan = planner.plan(free_road)
    assert plan.refinement.status is RefineStatus.SKIPPED  # the MCTS did not run
    assert "simulations" not in plan.refinement.extras
    np.testing.assert_allclose(plan.trajectory[:, :2], plan.initial[:, :2], atol=1e-9)
    left = planner._refine_budget(0.01)
    assert left.deadline_s == pytest.approx(0.03 - EMERGENCY_RESERVE_S) and left.simulations is None
    unbounded = _planner(budget=Budget(simulations=8))
    assert unbounded._refine_budget(10.0) is unbounded.config.budget  # no deadline: the budget as given


@pytest.mark.parametrize("option, value", [
    ("max_offroad_m", float("nan")), ("max_offroad_m", 0.0), ("esdf_resolution_m", -1.0),
    ("esdf_resolution_m", float("inf")), ("emergency_decel_mps2", float("nan")),
    ("emergency_horizon_s", 0), ("sampling_steps", 0), ("sampling_steps", 2.5)])
def test_bad_planner_options_are_rejected_naming_the_option(option, value):
    """NaN used to disable the off-road check silently (every comparison with NaN is False)."""
    with pytest.raises(ValueError, match=f"Planner.{option}"):
        Planner(proposal="constant_velocity", **{option: value})


def test_infinite_offroad_limit_is_an_explicit_off_switch():
    assert _planner(max_offroad_m=float("inf")).config.max_offroad_m == float("inf")


def test_planner_config_is_frozen_validated_and_built_from_keywords():
    from diffusearch.planner import PlannerConfig
    from diffusearch.refiners.mcts.refiner import MCTSConfig

    cfg = PlannerConfig(route_proposal=True, route_offsets_m=[-1, 0, 1], seed=3)
    assert cfg.route_offsets_m == (-1.0, 0.0, 1.0)  # stored as a tuple of floats
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.seed = 4
    with pytest.raises(ValueError, match="Planner.sampling_steps"):
        PlannerConfig(sampling_steps=0)
    p = Planner(config=cfg, proposal="constant_velocity")
    assert p.config is cfg and p.refiner.config.seed == 3  # the dict default takes config.seed
    # keywords build the config, or override the fields of a given one
    assert Planner(route_proposal=True, proposal="constant_velocity").config == \
        PlannerConfig(route_proposal=True)
    assert Planner(config=cfg, seed=5, proposal="constant_velocity").config.seed == 5
    with pytest.raises(TypeError, match="unknown option"):
        Planner(proposal="constant_velocity", bogus=1)
    # the refiner's Config instance is used as given
    mine = MCTSConfig(c_puct=2.0)
    assert Planner(config=cfg, refiner_config=mine, proposal="constant_velocity").refiner.config \
        is mine
    with pytest.raises(TypeError, match="MCTSConfig"):
        Planner(refiner_config=object(), proposal="constant_velocity")


def test_every_refiner_is_built_from_its_config_the_same_way():
    from diffusearch import refiners

    for name in ("none", "mcts", "pluto"):
        cls = refiners.refiner_class(name)
        default = cls.Config()
        assert refiners.get_refiner(name).config == default
        assert refiners.get_refiner(name, default).config is default
        assert refiners.get_refiner(name, {}).config == default
        assert cls(default).config is default
        with pytest.raises(ValueError, match="unknown config fields"):
            cls(bogus=1)
        with pytest.raises(TypeError, match="unknown option"):
            refiners.get_refiner(name, {"bogus": 1})

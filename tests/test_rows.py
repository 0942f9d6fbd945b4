"""The closed-loop settings of the DiffuSearch rows: drivable margin, guidance acceleration cap,
route-following prior, constant-velocity agent hypotheses."""

import dataclasses

import numpy as np
import pytest
import torch
from worlds import LANE_W, busy_scene, road_scene

from diffusearch import objectives as ob
from diffusearch.model import GuidanceConfig
from diffusearch.model.guidance import guide_x0
from diffusearch.planner import Planner
from diffusearch.proposals import constant_velocity_prediction, with_constant_velocity_agents
from diffusearch import rows as rows
from diffusearch.types import DT_S, Budget


def _straight(y: float, v: float = 10.0, steps: int = 80) -> np.ndarray:
    t = DT_S * np.arange(1, steps + 1)
    return np.stack([v * t, np.full(steps, y), np.zeros(steps), np.full(steps, v)], -1)


def test_drivable_margin_charges_a_plan_near_the_road_edge_only():
    scene = road_scene([])
    ctx = ob.planning_context(scene, constant_velocity_prediction(scene))
    plain = ob.ObjectiveSet.default().only("drivable")
    margin = plain.with_params(drivable={"margin_m": 0.5})
    # right road edge at y = -1.75; the ego (1.9 m wide) centred at y = -0.55 has 0.25 m left
    near_edge, centred = _straight(-0.55)[None], _straight(0.0)[None]
    assert ob.breakdown(plain, ctx, near_edge)["drivable"][0] == 0.0
    assert ob.breakdown(margin, ctx, near_edge)["drivable"][0] > 0.0
    assert ob.breakdown(margin, ctx, centred)["drivable"][0] == 0.0
    with pytest.raises(ValueError, match="margin_m"):
        plain.with_params(drivable={"margin_m": -1.0}).validate()


def test_accel_cap_bounds_the_near_future_displacement_of_guidance():
    x0 = torch.zeros(1, 2, 81, 4)
    x0[..., 0] = torch.arange(81) * 1.0
    x0[..., 2] = 1.0

    def cost(ego, boxes):  # pull the whole plan 5 m sideways
        return ((ego[..., 1] - 5.0) ** 2).sum(-1)

    def run(cap):
        cfg = GuidanceConfig(weight=1.0, max_step_m=5.0, accel_cap_mps2=cap)
        out = guide_x0(x0, lambda x: x, torch.zeros(1, 3), torch.ones(1, 1, 2), cost, cfg,
                       torch.ones(4))
        return (out[0, 0, :, 1] - x0[0, 0, :, 1]).abs()

    free, capped = run(None), run(2.0)
    k = torch.arange(81, dtype=torch.float32)
    assert torch.all(capped <= 0.5 * 2.0 * (k * DT_S) ** 2 + 1e-5)
    assert capped[10] <= 1.0 + 1e-5 and free[10] > 2.0  # 1 m at 1 s instead of metres
    assert torch.isclose(capped[-1], free[-1], atol=1e-4)  # far ahead the step is the same
    with pytest.raises(ValueError, match="accel_cap_mps2"):
        GuidanceConfig(accel_cap_mps2=0.0)


def _drifting(sc):
    """A proposal that drifts off the right road edge (6 m by its end)."""
    pred = constant_velocity_prediction(sc)
    ego = pred.ego.copy()
    ego[:, 1] -= np.linspace(0.0, 6.0, ego.shape[0])
    return dataclasses.replace(pred, ego=ego, source="drifting")


def test_route_prior_replaces_a_proposal_that_leaves_the_road():
    scene = road_scene([])
    kw = dict(refiner="none", proposal=_drifting, budget=Budget(simulations=8))
    off = Planner(**kw).plan(scene)
    on = Planner(route_proposal=True, **kw).plan(scene)
    assert off.proposal_source == "drifting"
    assert on.proposal_source == "drifting+route"
    assert on.breakdown["drivable"] < off.breakdown["drivable"]
    assert abs(on.trajectory[-1, 1]) < 0.5  # the route stays in the ego's lane
    # a proposal already as good as the route is kept (ties go to the diffusion proposal)
    keep = Planner(route_proposal=True, refiner="none", proposal="constant_velocity").plan(scene)
    assert keep.proposal_source == "constant_velocity"


def test_route_search_keeps_the_better_of_the_two_half_budget_searches():
    scene = road_scene([])
    kw = dict(refiner="mcts", proposal=_drifting, route_proposal=True)
    diffusion = Planner(budget=Budget(simulations=8), **kw).plan(scene)  # route rated better
    assert diffusion.proposal_source == "drifting+route"
    plain = Planner(budget=Budget(simulations=8), refiner="mcts", proposal=_drifting).plan(scene)
    both = Planner(route_search=True, budget=Budget(simulations=16), **kw).plan(scene)
    rewards = (plain.refinement.reward, diffusion.refinement.reward)
    assert both.refinement.reward == max(rewards)
    winner = plain if rewards[0] >= rewards[1] else diffusion
    assert both.proposal_source == winner.proposal_source == "drifting+route"
    np.testing.assert_array_equal(both.refinement.trajectory, winner.refinement.trajectory)
    # a route no better than the diffusion plan: the tie keeps the diffusion search's plan
    cv = dict(refiner="mcts", proposal="constant_velocity", route_proposal=True)
    tie = Planner(route_search=True, budget=Budget(simulations=16), **cv).plan(scene)
    assert tie.proposal_source == "constant_velocity"
    assert rows.make_planner("diffusearch_route_search").config.route_search
    assert not rows.make_planner("diffusearch").config.route_search


def test_route_proposal_set_reaches_idm_and_the_best_candidate_is_taken():
    scene = road_scene([])

    kw = dict(refiner="none", proposal=_drifting, route_proposal=True)
    slow_left = Planner(route_speed_fractions=(0.5,), route_offsets_m=(1.0,), **kw).plan(scene)
    assert slow_left.proposal_source == "drifting+route"
    assert abs(slow_left.trajectory[-1, 1] - 1.0) < 0.3  # the offset reaches the centre line
    assert slow_left.trajectory[-1, 3] < scene.ego_state[3]  # and the speed fraction the IDM
    # of (-1, 0, +1) m the first one puts the box over the right road edge: it is not taken
    pdm_set = Planner(route_offsets_m=(-1.0, 0.0, 1.0), **kw).plan(scene)
    assert pdm_set.proposal_source == "drifting+route"
    assert abs(pdm_set.trajectory[-1, 1] + 1.0) > 0.5
    assert pdm_set.breakdown["drivable"] == 0.0
    for bad in (dict(route_speed_fractions=()), dict(route_speed_fractions=(0.0,)),
                dict(route_offsets_m=(np.nan,))):
        with pytest.raises(ValueError, match="route_speed_fractions"):
            Planner(route_proposal=True, proposal="constant_velocity", **bad)


def test_constant_velocity_hypotheses_cover_agents_ahead_not_behind():
    scene = busy_scene()  # leader 30 m ahead, follower 15 m behind, one in lane 2 5 m ahead
    pred = constant_velocity_prediction(scene)
    world = with_constant_velocity_agents(scene, pred)
    extra = world.agent_ids[len(pred.agent_ids):]
    lon = {int(i): float(x) for i, x in zip(scene.agents.ids, scene.agents.x[:, scene.current])}
    assert sorted(extra) == sorted(i for i, x in lon.items() if x > 0)
    assert world.agents.shape == (len(world.agent_ids), 80, 4)
    ego_lane = abs(world.agents[len(pred.agent_ids):, 0, 1]) < LANE_W / 2
    assert ego_lane.any()


def test_benchmark_rows_use_the_closed_loop_settings_and_the_paper_row_does_not():
    ds = rows.make_planner("diffusearch")
    paper = rows.make_planner("diffusearch_paper")
    assert ds.config.route_proposal and not paper.config.route_proposal
    assert ds.objectives.params["drivable"].margin_m == rows.CLOSED_LOOP_DRIVABLE_MARGIN_M
    assert paper.objectives.params["drivable"].margin_m == 0.0
    assert ds.config.guidance_config.accel_cap_mps2 == rows.CLOSED_LOOP_GUIDANCE_ACCEL_CAP_MPS2
    assert paper.config.guidance_config is None and paper.model.guidance.accel_cap_mps2 is None
    assert not rows.make_planner("diffusion_only").config.route_proposal
    assert rows.make_planner("diffusion_mcts").config.route_proposal
    assert ds.config.route_offsets_m == (0.0,) and ds.config.route_speed_fractions == (1.0,)
    assert paper.config.route_offsets_m == (0.0,)
    for name in ("diffusearch_route_set", "diffusion_mcts_route_set"):
        alt = rows.make_planner(name).config
        assert alt.route_proposal and alt.route_offsets_m == rows.CLOSED_LOOP_ROUTE_OFFSETS_M
        assert alt.route_speed_fractions == rows.CLOSED_LOOP_ROUTE_SPEED_FRACTIONS
    shipped = rows.make_planner("diffusearch_shipped_schedule").config
    assert rows.make_planner("diffusearch_route_set").config.guidance_config == \
        shipped.guidance_config
    ten = rows.make_planner("diffusearch_10_steps").config
    wide = rows.make_planner("diffusearch_margin_1m")
    assert wide.objectives.params["drivable"].margin_m == 1.0 != rows.CLOSED_LOOP_DRIVABLE_MARGIN_M
    assert wide.guidance_objectives.params["drivable"].margin_m == 1.0
    assert wide.config == ten
    half = rows.make_planner("diffusearch_half_guidance").config.guidance_config
    late = rows.make_planner("diffusearch_late_guidance").config.guidance_config
    assert half == dataclasses.replace(shipped.guidance_config, weight=0.5)
    assert late == dataclasses.replace(shipped.guidance_config, t_max=0.25)
    assert shipped.guidance_config.weight == 1.0 and shipped.guidance_config.t_max == 0.5
    # diffusearch = the 10-step row with 5 steps and guidance for t <= 0.25 only
    assert shipped == dataclasses.replace(ten, sampling_steps=rows.CLOSED_LOOP_SAMPLING_STEPS)
    assert ds.config == dataclasses.replace(shipped, guidance_config=dataclasses.replace(
        shipped.guidance_config, t_max=rows.CLOSED_LOOP_GUIDANCE_T_MAX))
    assert ds.config.sampling_steps == 5 and ten.sampling_steps == 10
    assert ds.config.guidance_config.t_max == 0.25 == late.t_max


def test_every_row_builds_including_the_ablations():
    """Each named row makes a planner; an ablation drops exactly its objective (the one without
    drivable has no drivable margin to set) and keeps the closed-loop settings of the rest."""
    for name in rows.names():
        if name in rows.PEERS:
            continue  # third-party extra, covered by tests/test_peers.py
        assert hasattr(rows.make_planner(name), "plan"), name
    for term in ob.ObjectiveSet.default().names:
        ablated = rows.make_planner(f"diffusearch_no_{term}")
        assert term not in ablated.objectives.names and term not in ablated.guidance_objectives.names
        assert len(ablated.objectives.names) == 3 and ablated.config.route_proposal
        if term != "drivable":
            assert ablated.objectives.params["drivable"].margin_m == \
                rows.CLOSED_LOOP_DRIVABLE_MARGIN_M


def _straddling(sc):
    """A proposal that moves onto the lane line (y = 2.0), beside a faster follower's path."""
    pred = constant_velocity_prediction(sc)
    ego = pred.ego.copy()
    ego[:, 1] = np.minimum(np.linspace(0.1, 4.0, ego.shape[0]), 2.0)
    return dataclasses.replace(pred, ego=ego, source="straddling")


def test_route_choice_can_leave_out_a_follower_that_would_run_into_the_route():
    """A car 12 m behind at 20 m/s runs into the route prior from behind, and passes close
    beside the straddling proposal: the paper's term keeps the proposal, the choice without
    followers takes the route (and the row that sets it is registered)."""
    n = 20 + 1 + 230
    follower = np.stack([-12.0 + 20.0 * DT_S * (np.arange(n) - 20), np.zeros(n), np.zeros(n),
                         np.full(n, 20.0)], -1)
    scene = road_scene([follower])
    kw = dict(refiner="none", proposal=_straddling, route_proposal=True)
    paper = Planner(**kw).plan(scene)
    choice = Planner(route_choice_ignores_followers=True, **kw).plan(scene)
    assert paper.proposal_source == "straddling"
    assert choice.proposal_source == "straddling+route"
    assert rows.make_planner("diffusearch_route_choice").config.route_choice_ignores_followers
    assert not rows.make_planner("diffusearch").config.route_choice_ignores_followers

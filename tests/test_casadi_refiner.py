"""CasADi refiner: converges, deterministic, never worse than its proposal, exact dynamics and
bounds, failure flags.

The tiny hand-built road scene (``stopped_car_scene``/``cv_prediction``/``refiner_setup``) is
in tests/worlds.py (tests/test_pluto.py uses it too).
"""

from __future__ import annotations

import dataclasses
import functools
import time

import numpy as np
import pytest
from worlds import HORIZON, collides, cv_prediction, refiner_setup, stopped_car_scene

from diffusearch.types import Budget, RefineStatus


def cost(objs, ctx, traj) -> float:
    from diffusearch.objectives import mcts_reward

    return float(-np.asarray(mcts_reward(objs, ctx)(np.asarray(traj)[None]))[0])


@pytest.fixture(scope="module")
def refiner():
    from diffusearch.refiners import get_refiner

    return get_refiner("casadi")  # the NLP is built here, once


# ----------------------------------------------------------------------------- behaviour
CONVERGED = ("Solve_Succeeded", "Solved_To_Acceptable_Level")


def _check_dynamics_and_bounds(out, ctx, cfg):
    from diffusearch.dynamics import rollout

    traj, acts, v = out.trajectory, out.actions, ctx.vehicle
    assert traj.shape == (HORIZON, 4) and acts.shape == (HORIZON, 2)
    # the plan is the exact bicycle rollout of its actions, within the physical and rate bounds
    np.testing.assert_allclose(rollout(ctx.ego_state0[None], acts[None], v)[0], traj, atol=1e-6)
    assert np.all(acts[:, 0] >= -v.max_decel_mps2 - 1e-6)
    assert np.all(acts[:, 0] <= v.max_accel_mps2 + 1e-6)
    assert np.all(np.abs(acts[:, 1]) <= v.max_steer_rad + 1e-6)
    assert np.all(np.abs(np.diff(acts[:, 0])) <= cfg.max_jerk_mps3 * 0.1 + 1e-5)
    assert np.all(np.abs(np.diff(acts[:, 1])) <= v.max_steer_rate_radps * 0.1 + 1e-5)
    assert np.all(traj[:, 3] >= -1e-6)


def test_speeds_up_a_slow_proposal_with_exact_dynamics_and_bounds(refiner):
    _scene, pred, ctx, objs = refiner_setup(gap_m=None, ego_speed=2.0)  # band 7.5-15 m/s
    out = refiner.refine(pred, ctx, objs, Budget())
    assert out.extras["solver_status"] in CONVERGED and not out.failed, out.message
    assert not out.extras["kept_proposal"] and out.status is RefineStatus.OK, out.message
    # the regulariser towards the proposal's speed (speed_weight) holds it back from the band
    assert cost(objs, ctx, out.trajectory) < 0.7 * cost(objs, ctx, pred.ego)
    assert out.trajectory[:, 3].mean() > pred.ego[:, 3].mean() + 1.0
    assert out.reward == pytest.approx(-cost(objs, ctx, out.trajectory), rel=1e-6)
    _check_dynamics_and_bounds(out, ctx, refiner.config)


def test_keeps_clear_of_a_car_parked_close_to_the_lane(refiner):
    from diffusearch.objectives import breakdown

    _scene, pred, ctx, objs = refiner_setup(gap_m=30.0)
    ctx = dataclasses.replace(ctx, agent_boxes=ctx.agent_boxes + [0.0, 2.7, 0.0, 0.0, 0.0])
    before = breakdown(objs, ctx, pred.ego[None])["collision"][0]
    assert before > 0 and not collides(pred.ego, ctx)  # a near miss (gap 0.8 m < radius)
    out = refiner.refine(pred, ctx, objs, Budget())
    assert out.extras["solver_status"] in CONVERGED, out.message
    after = breakdown(objs, ctx, out.trajectory[None])["collision"][0]
    assert after < 0.5 * before and not collides(out.trajectory, ctx)
    assert cost(objs, ctx, out.trajectory) < cost(objs, ctx, pred.ego)
    _check_dynamics_and_bounds(out, ctx, refiner.config)


def test_brakes_or_swerves_for_a_stopped_car_it_would_hit(refiner):
    _scene, pred, ctx, objs = refiner_setup(gap_m=30.0)
    assert collides(pred.ego, ctx)  # constant velocity at 10 m/s into the car 30 m ahead
    out = refiner.refine(pred, ctx, objs, Budget())
    assert out.extras["solver_status"] in CONVERGED, out.message
    assert not collides(out.trajectory, ctx)
    assert cost(objs, ctx, out.trajectory) < 0.01 * cost(objs, ctx, pred.ego)
    _check_dynamics_and_bounds(out, ctx, refiner.config)


def test_one_problem_serves_other_vehicles_and_esdf_grids(refiner):
    from diffusearch.objectives import planning_context
    from diffusearch.types import VehicleParams

    truck = VehicleParams(length_m=8.0, width_m=2.4, wheelbase_m=5.0, rear_axle_to_center_m=2.5,
                          max_accel_mps2=1.5, max_steer_rad=0.4)
    scene = dataclasses.replace(stopped_car_scene(gap_m=None, ego_speed=2.0), vehicle=truck)
    pred = cv_prediction(scene)
    ctx = planning_context(scene, pred, esdf_size_m=80.0, esdf_resolution_m=0.5)
    objs = refiner_setup(gap_m=None)[3]
    built = len(refiner._ocps)
    out = refiner.refine(pred, ctx, objs, Budget())
    assert len(refiner._ocps) == built  # no rebuild: vehicle and world are parameters
    assert out.extras["solver_status"] in CONVERGED and not out.extras["kept_proposal"], out.message
    assert cost(objs, ctx, out.trajectory) < cost(objs, ctx, pred.ego)
    assert out.actions[:, 0].max() <= truck.max_accel_mps2 + 1e-6  # the truck's limits
    _check_dynamics_and_bounds(out, ctx, refiner.config)


def test_a_motorway_plan_that_leaves_the_road_comes_back(refiner):
    """At 30 m/s the plan runs 240 m (the context's ESDF grid is that large); a proposal that
    drifts off the road after ~220 m is brought back onto it."""
    from diffusearch.objectives import breakdown, planning_context

    scene = stopped_car_scene(gap_m=None, ego_speed=30.0)
    pred = cv_prediction(scene)
    x = pred.ego[:, 0]
    y = np.clip(x - 170.0, 0.0, None) * 0.1  # leaves the road (y <= 5.25 m) after ~220 m
    h = np.arctan2(np.gradient(y), np.gradient(x))
    pred = dataclasses.replace(pred, ego=np.stack([x, y, h, pred.ego[:, 3]], -1))
    objs = refiner_setup(gap_m=None)[3]
    ctx = planning_context(scene, pred)
    before = breakdown(objs, ctx, pred.ego[None])["drivable"][0]
    out = refiner.refine(pred, ctx, objs, Budget())
    assert before > 0 and not out.extras["kept_proposal"], out.message
    assert out.extras["solver_status"] in CONVERGED, out.message
    assert breakdown(objs, ctx, out.trajectory[None])["drivable"][0] < 0.5 * before


def test_a_proposal_with_zero_objective_is_returned_unchanged(refiner):
    _scene, pred, ctx, objs = refiner_setup(gap_m=None)  # free road, 10 m/s inside the speed band
    assert cost(objs, ctx, pred.ego) == 0.0
    out = refiner.refine(pred, ctx, objs, Budget())
    assert not out.failed and out.extras["solver_status"] == "skipped"
    assert out.status is RefineStatus.SKIPPED
    np.testing.assert_array_equal(out.trajectory, pred.ego)
    assert out.reward == 0.0


@functools.cache
def synthetic_case(kind: str, seed: int):
    """(scene, constant-velocity prediction, planning context with a 1 m ESDF)."""
    from diffusearch.objectives import planning_context
    from diffusearch.proposals import constant_velocity_prediction
    from diffusearch.synthetic import make_scenario

    scene = make_scenario(kind, seed)
    pred = constant_velocity_prediction(scene)
    return scene, pred, planning_context(scene, pred, esdf_resolution_m=1.0)


SYNTHETIC = [("stopped_vehicle", 0), ("unprotected_left", 0), ("pedestrian_crossing", 0),
             ("curve", 0)]


@pytest.mark.parametrize("kind,seed", SYNTHETIC)
def test_converges_on_synthetic_scenes_and_is_never_worse(refiner, kind, seed):
    from diffusearch.objectives import ObjectiveSet

    _scene, pred, ctx = synthetic_case(kind, seed)
    objs = ObjectiveSet.default()
    out = refiner.refine(pred, ctx, objs, Budget())
    assert out.extras["solver_status"] != "skipped"  # these proposals have something to improve
    assert out.extras["solver_status"] in CONVERGED and not out.failed, out.message
    assert out.extras["iterations"] < refiner.config.max_iter
    assert cost(objs, ctx, out.trajectory) <= cost(objs, ctx, pred.ego) + 1e-9
    assert out.status is (RefineStatus.KEPT_PROPOSAL if out.extras["kept_proposal"]
                          else RefineStatus.OK)
    if not out.extras["kept_proposal"]:
        _check_dynamics_and_bounds(out, ctx, refiner.config)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_never_worse_than_the_proposal_on_its_objective(refiner, seed):
    rng = np.random.default_rng(seed)
    _scene, pred, ctx, objs = refiner_setup(gap_m=float(rng.uniform(20, 60)))
    t = np.arange(1, HORIZON + 1) * 0.1
    ego = pred.ego.copy()  # a wiggly, slowing proposal
    ego[:, 1] += rng.uniform(0.3, 1.5) * np.sin(rng.uniform(0.5, 2.0) * t)
    ego[:, 0] = np.cumsum(np.full(HORIZON, 0.1 * rng.uniform(4, 12)))
    ego[:, 3] = np.gradient(ego[:, 0], 0.1)
    pred = dataclasses.replace(pred, ego=ego)
    out = refiner.refine(pred, ctx, objs, Budget())
    assert np.all(np.isfinite(out.trajectory))
    assert cost(objs, ctx, out.trajectory) <= cost(objs, ctx, ego) + 1e-9
    assert out.reward == pytest.approx(-cost(objs, ctx, out.trajectory), rel=1e-6)


def test_two_fresh_refiners_agree_whatever_ran_before_and_however_slow(monkeypatch):
    """The result depends on the iteration limit only: two fresh refiners, one of which has
    solved other problems first and runs on a clock that jumps a second per reading, return
    identical plans."""
    from diffusearch.objectives import ObjectiveSet
    from diffusearch.refiners import get_refiner

    objs = ObjectiveSet.default()
    _scene, pred, ctx = synthetic_case("stopped_vehicle", 0)
    first = get_refiner("casadi").refine(pred, ctx, objs, Budget())
    other = get_refiner("casadi")
    for kind, seed in SYNTHETIC[1:3]:
        other.refine(*synthetic_case(kind, seed)[1:], objs, Budget())
    real, ticks = time.perf_counter, iter(range(10**9))
    monkeypatch.setattr(time, "perf_counter", lambda: real() + next(ticks))  # a slow machine
    second = other.refine(pred, ctx, objs, Budget())
    monkeypatch.undo()
    assert first.extras["solver_status"] == second.extras["solver_status"] and first.extras["solver_status"] in CONVERGED
    assert first.extras["iterations"] == second.extras["iterations"]
    np.testing.assert_array_equal(first.trajectory, second.trajectory)
    np.testing.assert_array_equal(first.actions, second.actions)


# ----------------------------------------------------------------------------- failures
def test_iteration_limit_is_flagged_and_returns_the_better_of_iterate_and_proposal():
    from diffusearch.refiners import get_refiner

    _scene, pred, ctx, objs = refiner_setup(gap_m=None, ego_speed=2.0)
    out = get_refiner("casadi", max_iter=2).refine(pred, ctx, objs, Budget())
    assert out.failed is True
    assert "Maximum_Iterations_Exceeded" in out.message
    assert np.all(np.isfinite(out.trajectory))
    assert cost(objs, ctx, out.trajectory) <= cost(objs, ctx, pred.ego) + 1e-9


def test_deadline_is_respected_and_flagged():
    from diffusearch.refiners import get_refiner

    # tolerances out of reach: only the deadline can stop the solver
    refiner = get_refiner("casadi", tol=1e-30, acceptable_tol=1e-30, acceptable_iter=1000,
                          max_iter=100_000)
    _scene, pred, ctx = synthetic_case("stopped_vehicle", 0)
    objs = refiner_setup()[3]
    budget = Budget(deadline_s=0.2)
    refiner.refine(pred, ctx, objs, Budget(deadline_s=0.01))  # the first call: scoring set-up
    refiner.refine(pred, ctx, objs, Budget(deadline_s=0.5))  # builds the deadline's solver
    t0 = time.perf_counter()
    out = refiner.refine(pred, ctx, objs, budget)
    assert time.perf_counter() - t0 < budget.deadline_s + 0.15  # slack for a loaded machine
    assert out.failed is True and "Deadline_Reached" in out.message
    assert out.extras["iterations"] > 0  # stopped by the iteration callback, not before
    assert cost(objs, ctx, out.trajectory) <= cost(objs, ctx, pred.ego) + 1e-9
    late = refiner.refine(pred, ctx, objs, Budget(deadline_s=1e-4))  # over before it starts
    assert late.failed is True and late.extras["solver_status"] == "Deadline_Reached"
    np.testing.assert_array_equal(late.trajectory, pred.ego)


def test_infeasible_problem_returns_flagged_result(refiner):
    # the current speed (60 m/s) is above the vehicle's limit (45 m/s): no feasible point
    _scene, pred, ctx, objs = refiner_setup(gap_m=None, ego_speed=60.0)
    out = refiner.refine(pred, ctx, objs, Budget())
    assert out.failed is True
    assert np.all(np.isfinite(out.trajectory)) and out.trajectory.shape == (HORIZON, 4)
    assert cost(objs, ctx, out.trajectory) <= cost(objs, ctx, pred.ego) + 1e-9


def test_broken_context_never_raises(refiner):
    _scene, pred, ctx, objs = refiner_setup(gap_m=30.0)
    bad = dataclasses.replace(ctx, agent_boxes=np.zeros((1, 7, 5)))  # wrong time axis
    out = refiner.refine(pred, bad, objs, Budget())
    assert out.failed is True and "agent_boxes" in out.message
    np.testing.assert_array_equal(out.trajectory, pred.ego)


def test_malformed_proposal_raises_naming_the_field(refiner):
    _scene, pred, ctx, objs = refiner_setup(gap_m=30.0)
    ego = pred.ego.copy()
    ego[3, 1] = np.nan
    with pytest.raises(ValueError, match="prediction.ego"):
        refiner.refine(dataclasses.replace(pred, ego=ego), ctx, objs, Budget())


def test_config_is_validated():
    from diffusearch.refiners.casadi import CasadiConfig, CasadiRefiner

    with pytest.raises(ValueError, match="horizon_steps"):
        CasadiRefiner(CasadiConfig(substeps=3))
    with pytest.raises(ValueError, match="solver"):
        CasadiRefiner(solver="nope")
    with pytest.raises(ValueError, match="check_every == substeps"):
        CasadiRefiner(form="slack", check_every=1)
    with pytest.raises(ValueError, match="unknown config fields"):
        CasadiRefiner(max_wall_time_s=0.5)  # no wall-time limit: Budget.deadline_s stops

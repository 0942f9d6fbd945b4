"""Baseline planners in closed loop: expert replay, IDM lane following, PDM-Closed."""

import numpy as np
from worlds import LANE_W, busy_scene, const_speed, road_scene

from diffusearch.baselines import ExpertPlanner, IDMPlanner, PDMClosedPlanner
from diffusearch.metrics import run_metrics
from diffusearch.sim import simulate

N = 20 + 1 + 230


def _stopped_ahead(dist_m: float, ego_v: float = 10.0):
    """A car standing in the ego's lane ``dist_m`` ahead, and one passing in the other lane."""
    return road_scene([const_speed(dist_m, 0.0, 0.0, N), const_speed(-30.0, LANE_W, 12.0, N)],
                      ego_v=ego_v)


def test_expert_plan_is_the_log_and_extrapolates_past_it():
    sc = busy_scene()
    p = ExpertPlanner()
    p.set_log(sc)
    plan = p.plan(sc)
    fut, _ = sc.expert(80)
    np.testing.assert_allclose(plan.trajectory, fut)
    short = sc.__class__(**{**{f: getattr(sc, f) for f in sc.__slots__},
                            "ego": sc.ego.window(0, 20 + 31)})  # log ends 3 s ahead
    p.set_log(short)
    plan = p.plan(short)
    assert plan.trajectory.shape == (80, 4) and np.all(np.isfinite(plan.trajectory))
    dx = np.diff(plan.trajectory[:, 0])
    np.testing.assert_allclose(dx, 1.0, atol=1e-9)  # 10 m/s at 0.1 s, also past the log


def test_idm_planner_stops_behind_stopped_car():
    r = simulate(_stopped_ahead(45.0), IDMPlanner(), agents="log", duration_s=10.0)
    gap = r.agents.x[0] - r.ego[:, 0] - 0.5 * (4.5 + 4.7)
    assert gap.min() > 0.2 and r.ego[-1, 3] < 0.3
    np.testing.assert_allclose(r.ego[:, 1], 0.0, atol=0.05)  # stays in its lane
    m = run_metrics(r)
    assert m["no_ego_at_fault_collisions"] == 1.0 and m["drivable_area_compliance"] == 1.0


def test_idm_planner_reaches_speed_limit_on_free_road():
    r = simulate(road_scene([], ego_v=8.0), IDMPlanner(), agents="log", duration_s=15.0)
    assert abs(r.ego[-1, 3] - 15.0) < 1.0  # the lane's limit in the test world
    assert run_metrics(r)["score"] > 0.9


def test_pdm_closed_scores_15_proposals_and_avoids_the_stopped_car():
    sc = _stopped_ahead(45.0)
    plan = PDMClosedPlanner().plan(sc)
    assert len(plan.extras["scores"]) == 15 and plan.trajectory.shape == (80, 4)
    scores = np.asarray(plan.extras["scores"]).reshape(5, 3)  # speed fraction x offset (-1, 0, 1)
    # 1 m to the right puts the ego's corners off the road (lane 1 is the right-most): 0
    assert np.all(scores[:, 0] == 0.0) and np.all(scores[:, 1:] > 0.5)
    assert plan.extras["best"] % 3 != 0
    gap = sc.agents.x[0, 20] - plan.trajectory[:, 0] - 0.5 * (4.5 + 4.7)
    assert gap.min() > 0.0  # the executed proposal brakes for the stopped car
    r = simulate(sc, PDMClosedPlanner(), agents="idm", duration_s=10.0)
    gap = r.agents.x[0] - r.ego[:, 0] - 0.5 * (4.5 + 4.7)
    assert gap.min() > 0.0 and r.ego[-1, 3] < 1.0
    assert run_metrics(r)["no_ego_at_fault_collisions"] == 1.0


def test_pdm_closed_emergency_brake_when_every_proposal_collides():
    sc = _stopped_ahead(9.0, ego_v=15.0)
    plan = PDMClosedPlanner().plan(sc)
    assert plan.emergency_brake and max(plan.extras["scores"]) == 0.0
    assert np.all(np.diff(plan.trajectory[:, 3]) <= 1e-9) and plan.trajectory[-1, 3] == 0.0

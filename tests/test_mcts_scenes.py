"""MCTS refinement on synthetic scenes with the shared objectives (``objectives.mcts_reward``).

The proposal is the constant-velocity ego with the agents' recorded futures as the joint
prediction (a perfect predictor): in "cut_in", "stopped_vehicle" and "lead_brake" that ego
collides; the refined plan must be collision-free against the same agents (exact python-fcl)
and inside the drivable area. In "free_road" the proposal is already safe and must be kept.
"""

import dataclasses

import numpy as np
import pytest

from diffusearch.geometry import box_corners, fcl_first_collision
from diffusearch.refiners.base import ego_boxes, emergency_brake
from diffusearch.types import Budget, RefineStatus

import diffusearch.synthetic  # noqa: E402,F401
from diffusearch import objectives  # noqa: E402

COLLIDING = ("cut_in", "stopped_vehicle", "lead_brake")
SEEDS = range(4)


pytestmark = pytest.mark.usefixtures("batch1_torch")  # see tests/conftest.py


def _case(kind: str, seed: int):
    """(scene, prediction = CV ego + recorded agents, context with a 1 m ESDF)."""
    from diffusearch.proposals import constant_velocity_prediction, expert_prediction
    from diffusearch.synthetic import make_scenario

    scene = make_scenario(kind, seed)
    pred = dataclasses.replace(expert_prediction(scene),
                               ego=constant_velocity_prediction(scene).ego, source="cv+recorded")
    return scene, pred, objectives.planning_context(scene, pred, esdf_resolution_m=1.0)


def _collision_step(traj, scene, pred) -> int:
    return fcl_first_collision(ego_boxes(traj, scene.vehicle), pred.agent_boxes(), pred.agent_valid)


def _outside_m(traj, scene) -> float:
    """Largest distance of an ego box corner outside the drivable area [m] (exact, shapely)."""
    import shapely

    corners = box_corners(ego_boxes(traj, scene.vehicle)).reshape(-1, 2)
    d = shapely.distance(scene.map.drivable_area, shapely.points(corners))
    return float(d.max())


def _refine(pred, ctx, **cfg):
    from diffusearch.refiners import get_refiner

    return get_refiner("mcts", **cfg).refine(pred, ctx, objectives.ObjectiveSet.default(), Budget())


def _planned(pred, ctx):
    """The MCTS refinement followed by the planner's emergency-brake stage (as
    ``Planner.plan`` runs them): (executed trajectory, braked, refinement)."""
    ref = _refine(pred, ctx)
    traj, _, braked = emergency_brake(ref.trajectory, ref.actions, ctx)
    return traj, braked, ref


@pytest.mark.slow
def test_refined_plan_avoids_the_collision():
    outcomes = []
    for kind in COLLIDING:
        for seed in SEEDS:
            scene, pred, ctx = _case(kind, seed)
            assert _collision_step(pred.ego, scene, pred) >= 0, "scene premise: CV collides"
            traj, braked, ref = _planned(pred, ctx)
            ok = (_collision_step(traj, scene, pred) < 0 and _outside_m(traj, scene) < 0.25)
            outcomes.append((kind, seed, ok, braked, round(ref.reward, 2)))
    rate = np.mean([o[2] for o in outcomes])
    assert rate >= 0.95, outcomes


@pytest.mark.slow
def test_safe_proposal_is_kept():
    dists = []
    for seed in SEEDS:
        scene, pred, ctx = _case("free_road", seed)
        assert _collision_step(pred.ego, scene, pred) < 0, "scene premise: CV is safe"
        traj, braked, _ = _planned(pred, ctx)
        dists.append(float(np.linalg.norm(traj[:, :2] - pred.ego[:, :2], axis=1).mean()))
        assert not braked
    assert np.mean(dists) <= 0.5, dists


def test_refinement_fields_and_budget():
    scene, pred, ctx = _case("stopped_vehicle", 0)
    ref = _refine(pred, ctx)
    info = ref.extras
    assert ref.trajectory.shape == (80, 4) and ref.actions.shape == (80, 2)
    assert info["simulations"] == 256 and int(np.sum(info["visits"])) == 256
    assert ref.reward > info["proposal_reward"]  # the search improved on the proposal
    assert ref.status is RefineStatus.OK
    assert 0 < info["reward_time_s"] < ref.time_s
    again = _refine(pred, ctx)
    np.testing.assert_array_equal(ref.trajectory, again.trajectory)  # deterministic


def test_malformed_proposal_is_a_clear_error():
    scene, pred, ctx = _case("free_road", 0)
    bad = pred.ego.copy()
    bad[10, 1] = np.nan
    with pytest.raises(ValueError, match="prediction.ego contains NaN"):
        _refine(dataclasses.replace(pred, ego=bad), ctx)
    with pytest.raises(ValueError, match=r"prediction.ego must be \[T, 4\]"):
        _refine(dataclasses.replace(pred, ego=pred.ego[:, :2]), ctx)

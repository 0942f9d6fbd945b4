"""PLUTO-style rule-based refiner: candidates, selection by the PDM/PLUTO scorer, failure flag."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from worlds import HORIZON, collides, refiner_setup  # the tiny hand-built road scene

from diffusearch.types import Budget, RefineStatus


def test_candidates_start_with_the_proposal_and_apply_offsets_and_scalings():
    from diffusearch.refiners.pluto import perturb_candidates

    scene, pred, ctx, objs = refiner_setup(gap_m=None)
    plans, off, sc = perturb_candidates(ctx.ego_state0, pred.ego, (0.0, -1.0, 1.0),
                                        (1.0, 0.5, 0.0), ramp_s=3.0)
    assert plans.shape == (9, HORIZON, 4) and off.shape == sc.shape == (9,)
    np.testing.assert_array_equal(plans[0], pred.ego)
    for k in range(9):
        # the lateral offset is fully applied after the ramp (the road runs along +x)
        np.testing.assert_allclose(plans[k, -1, 1], pred.ego[-1, 1] + off[k], atol=1e-9)
        # the speed factor blends from 1 to the scaling over the 3 s ramp, then stays
        np.testing.assert_allclose(plans[k, 30:, 3], sc[k] * pred.ego[30:, 3])
        np.testing.assert_allclose(plans[k, 0, 3], pred.ego[0, 3], rtol=0.01)
        travelled = np.diff(plans[k, 30:, 0])  # 10 m/s x scale x 0.1 s per step
        np.testing.assert_allclose(travelled, sc[k] * 1.0, atol=1e-9)


@pytest.fixture(scope="module")
def refiner():
    from diffusearch.refiners import get_refiner

    return get_refiner("pluto")


def test_avoids_the_stopped_car_and_never_scores_below_the_proposal(refiner):
    scene, pred, ctx, objs = refiner_setup(gap_m=30.0)
    assert collides(pred.ego, ctx)
    out = refiner.refine(pred, ctx, objs, Budget())
    assert out.trajectory.shape == (HORIZON, 4) and out.actions.shape == (HORIZON, 2)
    assert not out.failed, out.message
    assert not collides(out.trajectory, ctx)
    assert out.extras["candidate"] != 0  # the (colliding) proposal lost
    assert out.status is RefineStatus.OK
    assert out.extras["score"] >= out.extras["proposal_score"]
    assert out.extras["score_terms"]  # the scorer's terms are reported
    assert np.all(np.isfinite(out.trajectory))


def test_free_road_keeps_the_proposal(refiner):
    scene, pred, ctx, objs = refiner_setup(gap_m=None)
    out = refiner.refine(pred, ctx, objs, Budget())
    assert not out.failed, out.message
    assert out.extras["candidate"] == 0 and "emergency_brake" not in out.extras
    assert out.status is RefineStatus.KEPT_PROPOSAL
    np.testing.assert_array_equal(out.trajectory, pred.ego)  # the selected plan itself


def test_the_planner_brakes_when_every_candidate_collides():
    """PLUTO does not brake; the Planner's one emergency-brake stage after it does."""
    from diffusearch.planner import Planner
    from diffusearch.refiners import get_refiner

    scene, pred, ctx, objs = refiner_setup(gap_m=12.0)  # 1.2 s ahead at 10 m/s
    # only forward candidates in the own lane: none avoids the car
    cfg = dict(lateral_offsets_m=(0.0,), speed_scales=(1.0, 0.9))
    out = get_refiner("pluto", **cfg).refine(pred, ctx, objs, Budget())
    assert "emergency_brake" not in out.extras and collides(out.trajectory, ctx)
    planner = Planner(refiner="pluto", refiner_config=cfg, proposal=lambda s: pred,
                      objectives=objs, guidance=False)
    plan = planner.plan(scene)
    assert plan.emergency_brake is True
    assert plan.trajectory[-1, 3] < 1e-6  # braked to a stop
    assert np.all(np.diff(plan.trajectory[:, 3]) <= 1e-9)


def test_a_tight_deadline_evaluates_fewer_candidates():
    from diffusearch.refiners import get_refiner

    scene, pred, ctx, objs = refiner_setup(gap_m=30.0)
    r = get_refiner("pluto")
    full = r.refine(pred, ctx, objs, Budget(deadline_s=10.0))
    assert full.extras["num_candidates"] == 25 and not full.extras["reduced_candidates"]
    tight = r.refine(pred, ctx, objs, Budget(deadline_s=1e-3))  # below the measured time
    assert tight.extras["reduced_candidates"] and tight.extras["num_candidates"] == 5
    assert tight.extras["lateral_offset_m"] == 0.0


def test_missing_scene_is_flagged_and_returns_the_proposal(refiner):
    scene, pred, ctx, objs = refiner_setup(gap_m=30.0)
    out = refiner.refine(pred, dataclasses.replace(ctx, scene=None), objs, Budget())
    assert out.failed is True and "scene" in out.message
    assert out.status is RefineStatus.FAILED and not out.extras
    np.testing.assert_array_equal(out.trajectory, pred.ego)


def test_config_is_validated():
    from diffusearch.refiners.pluto import PlutoConfig, PlutoRefiner

    with pytest.raises(ValueError, match="speed_scales"):
        PlutoRefiner(PlutoConfig(speed_scales=(1.0, -0.5)))
    with pytest.raises(ValueError, match="lateral_offsets_m"):
        PlutoRefiner(PlutoConfig(lateral_offsets_m=()))

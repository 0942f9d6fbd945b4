"""MCTS consistency with the proposal (paper sec. 3.2: a focused search around the initial plan).

* the "track" completion re-converges to the proposal's executed trajectory (closed form);
* safe synthetic proposals (constant velocity / expert on free_road and curve) are barely moved;
* the refined plan never scores worse than the proposal's own bicycle replay on the reward it
  optimises, checked independently with ``dynamics.rollout`` and ``objectives.mcts_reward``.
"""

import dataclasses

import numpy as np
import pytest

from diffusearch.dynamics import actions_from_trajectory, rollout
from diffusearch.refiners.mcts.completion import ramp_inverses, track_completion
from diffusearch.types import Budget, RefineStatus, VehicleParams

import diffusearch.synthetic  # noqa: E402,F401
from diffusearch import objectives  # noqa: E402

VEH = VehicleParams()


pytestmark = pytest.mark.usefixtures("batch1_torch")  # see tests/conftest.py


def _case(kind: str, seed: int, proposal: str):
    from diffusearch.proposals import constant_velocity_prediction, expert_prediction
    from diffusearch.synthetic import make_scenario

    scene = make_scenario(kind, seed)
    pred = expert_prediction(scene)
    if proposal == "cv":
        pred = dataclasses.replace(pred, ego=constant_velocity_prediction(scene).ego)
    return scene, pred, objectives.planning_context(scene, pred, esdf_resolution_m=1.0)


def _refine(pred, ctx, **cfg):
    from diffusearch.refiners import get_refiner

    return get_refiner("mcts", **cfg).refine(pred, ctx, objectives.ObjectiveSet.default(), Budget())


def _replay(pred, ctx) -> np.ndarray:
    """[T, 4] the proposal as the reference bicycle model executes it from the current state
    (dead-beat inversion smoothed over the refiner's default window, as the refiner does)."""
    from diffusearch.refiners.mcts import MCTSConfig
    from diffusearch.refiners.mcts.refiner import smooth_actions

    s0 = np.asarray(ctx.ego_state0, np.float64)[None]
    acts = actions_from_trajectory(s0, np.asarray(pred.ego, np.float64)[None], ctx.vehicle,
                                   ctx.dt_s)[0]
    acts = smooth_actions(acts, MCTSConfig().proposal_smoothing_steps)
    return rollout(s0, acts[None], ctx.vehicle, ctx.dt_s)[0]


def test_track_completion_reconverges_to_the_reference():
    """A prefix left the ego 0.6 m aside, 1 m behind, 1 m/s slower and turned by 0.02 rad on
    a curved, accelerating reference: 3 s later the corrected completion is back on it
    (Euler model, independent rollout)."""
    s0 = np.array([0.0, 0.0, 0.1, 12.0])
    ref_acts = np.tile([0.5, 0.02], (80, 1))
    ref = np.concatenate([s0[None], rollout(s0[None], ref_acts[None], VEH)[0]])  # [81, 4]
    k0, n = 20, 30
    c, s = np.cos(ref[k0, 2]), np.sin(ref[k0, 2])
    start = ref[k0] + np.array([-1.0 * c - 0.6 * s, -1.0 * s + 0.6 * c, 0.02, -1.0])
    traj = np.zeros((1, 80, 4))
    traj[0, k0 - 1] = start
    acc, tan = track_completion(traj, np.array([k0]), ref_acts[None, :, 0].astype(np.float32),
                                np.tan(ref_acts[None, :, 1]).astype(np.float32), ref,
                                ramp_inverses(n), n, VEH, 0.1)
    tail = np.stack([acc[0, k0:], np.arctan(tan[0, k0:])], -1)
    out = rollout(start[None], tail[None], VEH)[0]  # steps k0+1..80
    err_start = np.hypot(*(start[:2] - ref[k0, :2]))
    err_end = np.hypot(*(out[n - 1, :2] - ref[k0 + n, :2]))
    err_after = np.hypot(*(out[n - 1:, :2] - ref[k0 + n:, :2]).T).max()
    assert err_start > 1.1 and err_end < 0.2 and err_after < 0.25, (err_start, err_end, err_after)
    assert abs(out[n - 1, 3] - ref[k0 + n, 3]) < 0.05
    np.testing.assert_allclose(acc[0, k0 + n:], ref_acts[k0 + n:, 0], atol=1e-6)  # window only
    # replaying the reference's actions instead keeps (and grows) the error
    drift = rollout(start[None], ref_acts[None, k0:], VEH)[0]
    assert np.hypot(*(drift[n - 1, :2] - ref[k0 + n, :2])) > 5 * err_end


SAFE = ([("free_road", s, "cv") for s in (0, 1, 3, 4)] + [("free_road", s, "expert") for s in range(4)]
        + [("curve", 0, "expert"), ("curve", 4, "expert")])  # premise checked below


@pytest.mark.slow
def test_safe_proposals_stay_close():
    dists = []
    for kind, seed, proposal in SAFE:
        scene, pred, ctx = _case(kind, seed, proposal)
        cost = objectives.breakdown(objectives.ObjectiveSet.default(), ctx, pred.ego[None])
        assert cost["collision"][0] == 0 and cost["drivable"][0] == 0, "premise: safe proposal"
        ref = _refine(pred, ctx)
        dists.append(float(np.linalg.norm(ref.trajectory[:, :2] - pred.ego[:, :2], axis=1).mean()))
    assert np.mean(dists) <= 0.5, dists


MIXED = [("free_road", 2, "cv"), ("curve", 0, "cv"), ("curve", 0, "expert"),
         ("cut_in", 0, "expert"), ("lead_brake", 1, "cv"), ("stopped_vehicle", 2, "cv")]


@pytest.mark.slow
def test_never_worse_than_the_proposal():
    from diffusearch.refiners.base import emergency_brake, first_collision

    for kind, seed, proposal in MIXED:
        scene, pred, ctx = _case(kind, seed, proposal)
        reward = objectives.mcts_reward(objectives.ObjectiveSet.default(), ctx)
        ref = _refine(pred, ctx)
        r_prop = float(reward(_replay(pred, ctx)[None])[0])
        r_ref = float(reward(ref.trajectory[None])[0])
        # the planner's emergency brake is a safety override and may cost reward; none here
        assert not emergency_brake(ref.trajectory, ref.actions, ctx)[2], (kind, seed, proposal)
        tol = 1e-4 * max(1.0, abs(r_prop))  # the search rolls out in float32 (~1e-5 m)
        r_self = float(reward(np.asarray(pred.ego)[None])[0])
        assert r_ref >= r_prop - tol, (kind, seed, proposal, r_ref, r_prop)
        assert r_ref >= r_self - tol, (kind, seed, proposal, r_ref, r_self)
        # the returned actions execute to the returned trajectory (a kept proposal: closely)
        again = rollout(ctx.ego_state0[None], ref.actions[None], ctx.vehicle, ctx.dt_s)[0]
        err = np.abs(again[:, :2] - ref.trajectory[:, :2]).max()
        kept = ref.status in (RefineStatus.KEPT_PROPOSAL, RefineStatus.SKIPPED)
        assert err < (1.0 if kept else 5e-3), err
        if kept:
            assert r_ref == pytest.approx(max(r_prop, r_self), rel=1e-3, abs=tol)
        assert first_collision(ref.trajectory, ctx, 30) < 0 or kind == "free_road"


def test_zero_objective_proposal_is_returned_unchanged():
    scene, pred, ctx = _case("free_road", 0, "cv")
    ref = _refine(pred, ctx)
    assert ref.status is RefineStatus.SKIPPED and ref.reward == 0.0
    assert ref.extras["simulations"] == 0  # returned without searching
    np.testing.assert_array_equal(ref.trajectory, pred.ego)


def test_completion_option_is_validated_and_replay_still_runs():
    from diffusearch.refiners import get_refiner

    with pytest.raises(ValueError, match="completion"):
        get_refiner("mcts", completion="nearest")
    scene, pred, ctx = _case("stopped_vehicle", 0, "cv")
    a, b = _refine(pred, ctx, completion="replay"), _refine(pred, ctx, completion="track")
    assert a.reward > a.extras["proposal_reward"] and b.reward > b.extras["proposal_reward"]
    assert not np.allclose(a.trajectory, b.trajectory)

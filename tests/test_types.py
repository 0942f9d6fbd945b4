"""Data model: validate() names the field and the reason; Tracks helpers keep shapes."""

import dataclasses
import functools

import numpy as np
import pytest

from diffusearch.synthetic import make_scenario
from diffusearch.types import Tracks, VehicleParams


@functools.lru_cache(maxsize=None)
def _scene():
    return make_scenario("free_road", 0)


def _with_agents(scene, **changes):
    return dataclasses.replace(scene, agents=dataclasses.replace(scene.agents, **changes))


def test_valid_scene_passes():
    _scene().validate()


@pytest.mark.parametrize("field", ["x", "y", "heading", "speed", "vx", "vy"])
def test_nan_is_caught_and_named(field):
    s = _scene()
    bad = getattr(s.agents, field).copy()
    bad[1, 7] = np.nan
    with pytest.raises(ValueError, match=rf"agents\.{field}: contains NaN"):
        _with_agents(s, **{field: bad}).validate()


def test_shape_errors_are_named():
    s = _scene()
    with pytest.raises(ValueError, match=r"agents\.heading: shape"):
        _with_agents(s, heading=s.agents.heading[:, :-1]).validate()
    with pytest.raises(ValueError, match=r"agents\.length: shape"):
        _with_agents(s, length=s.agents.length[:-1]).validate()
    with pytest.raises(ValueError, match=r"ego\.valid: shape"):
        dataclasses.replace(s, ego=dataclasses.replace(s.ego, valid=s.ego.valid[:, :10])).validate()


def test_other_scene_errors_are_named():
    s = _scene()
    two = Tracks.concat([s.ego, dataclasses.replace(s.ego, ids=s.ego.ids + 99)])
    with pytest.raises(ValueError, match="exactly 1 track"):
        dataclasses.replace(s, ego=two).validate()
    with pytest.raises(ValueError, match="current=999"):
        dataclasses.replace(s, current=999).validate()
    with pytest.raises(ValueError, match="route: unknown lane 424242"):
        dataclasses.replace(s, route=(424242,)).validate()
    with pytest.raises(ValueError, match=r"agents\.ids: not unique"):
        _with_agents(s, ids=np.zeros_like(s.agents.ids)).validate()
    with pytest.raises(ValueError, match="length and width"):
        _with_agents(s, width=np.zeros_like(s.agents.width)).validate()


def test_map_validate_names_the_lane():
    m = _scene().map
    lid = next(iter(m.lanes))
    lanes = dict(m.lanes)
    lanes[lid] = dataclasses.replace(lanes[lid], successors=(777777,))
    with pytest.raises(ValueError, match=f"lane {lid}: links to unknown lane 777777"):
        dataclasses.replace(m, lanes=lanes).validate()
    lanes[lid] = dataclasses.replace(m.lanes[lid], centerline=np.zeros((1, 2)))
    with pytest.raises(ValueError, match=rf"lane {lid}\.centerline"):
        dataclasses.replace(m, lanes=lanes).validate()


def test_vehicle_params_validate():
    VehicleParams().validate()
    with pytest.raises(ValueError, match="wheelbase_m"):
        VehicleParams(wheelbase_m=-1.0).validate()
    with pytest.raises(ValueError, match="rear_axle_to_center_m"):
        VehicleParams(rear_axle_to_center_m=3.0).validate()


def test_tracks_window_select_and_views():
    s = _scene()
    a = s.agents
    w = a.window(a.num_steps - 5, a.num_steps + 5)  # past the end: padded invalid
    assert w.num_steps == 10 and w.valid[:, 5:].sum() == 0 and (w.x[:, 5:] == 0).all()
    np.testing.assert_array_equal(w.x[:, :5], a.x[:, -5:])
    assert w.t0_s == pytest.approx(a.t0_s + (a.num_steps - 5) * a.dt_s)
    sub = a.select([0, 2])
    assert sub.num_agents == 2 and sub.ids.tolist() == a.ids[[0, 2]].tolist()
    assert a.states().shape == (a.num_agents, a.num_steps, 4)
    assert a.boxes().shape == (a.num_agents, a.num_steps, 5)
    hist = s.ego_history()
    assert hist.shape == (21, 4)
    np.testing.assert_array_equal(hist[-1], s.ego_state)
    exp, valid = s.expert(80)
    assert exp.shape == (80, 4) and valid.all()
    np.testing.assert_array_equal(exp[0], s.ego.states()[0, s.current + 1])
    assert s.agents_future(80).num_steps == 80


def test_refinement_and_plan_are_typed_and_read_only():
    import copy
    import pickle

    from diffusearch.types import Plan, Refinement, RefineStatus

    traj, acts = np.zeros((3, 4)), np.zeros((3, 2))
    bd = {"comfort": 0.5}
    ref = Refinement(traj, acts, reward=-0.5, breakdown=bd, status=RefineStatus.KEPT_PROPOSAL,
                     extras={"simulations": 0})
    bd["comfort"] = 9.0  # a copy is stored
    assert ref.breakdown == {"comfort": 0.5} and not ref.failed and ref.message == ""
    with pytest.raises(TypeError):
        ref.breakdown["comfort"] = 1.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        ref.status = RefineStatus.OK
    with pytest.raises(TypeError, match="RefineStatus"):
        Refinement(traj, acts, status="failed")
    bare = Refinement(traj, acts)  # the defaults: unscored, OK, nothing extra
    assert np.isnan(bare.reward) and bare.status is RefineStatus.OK and not bare.extras
    assert Refinement(traj, acts, status=RefineStatus.FAILED).failed

    plan = Plan(traj, traj, timings_s={"refine": 0.1}, refinement=ref, extras={"best": 2})
    assert not plan.emergency_brake and np.isnan(plan.time_s) and plan.proposal_source == ""
    assert not hasattr(plan, "refined") and not hasattr(plan, "info")
    with pytest.raises(TypeError):
        plan.extras["best"] = 1
    for copied in (pickle.loads(pickle.dumps(plan)), copy.deepcopy(plan)):
        assert copied.timings_s == plan.timings_s and copied.extras == plan.extras
        assert copied.refinement.status is RefineStatus.KEPT_PROPOSAL
        with pytest.raises(TypeError):
            copied.refinement.extras["simulations"] = 1
